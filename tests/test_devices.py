"""Renders split over several devices (issue 18): the tiles, and between passes their state, are
split over the local devices by `jax.shard_map`, and the image is bit-identical to one device's for
the same key. CPU stands in for accelerators: a subprocess forces 2 host devices
(``--xla_force_host_platform_device_count=2``), since the device count is fixed when JAX starts."""

import json
import os
import subprocess
import sys

import jax
import pytest

import jaxmcv

# In the 2-device process, on 1 and on 2 devices: MC through `render` (one program), MCV through
# `render_passes` (init, passes, finalize, the state sharded in between: the CLI's path; RMC's state
# goes the same way, a pytree with a leading pixel axis, and is not rendered here for the CI budget);
# an odd tile count (3 tiles of 13 pixels) so that the split pads a tile. Prints a JSON verdict.
_SCRIPT = r"""
import json, sys, jax, numpy as np, jaxmcv
from jaxmcv import MC, MCV, load_scene, render, render_passes
assert len(jax.local_devices()) == 2, jax.local_devices()
out = {}
cases = {"mc": ("cornell-box", MC(light_sampler="tree", sampler="stratified")),
         "mcv": ("cornell-box:lights=40", MCV())}
for name, (spec, est) in cases.items():
    scene = load_scene(spec, resolution=(6, 6))
    est = est.prepare(scene) if hasattr(est, "prepare") else est
    key = jax.random.key(11)
    if name == "mc":
        one = render(scene, est, spp=16, key=key, tile=13, devices=1)
        two = render(scene, est, spp=16, key=key, tile=13, devices=2)
    else:
        one = render_passes(scene, est, key=key, spp=24, pass_spp=8, tile=13, devices=1, progress=False)
        two = render_passes(scene, est, key=key, spp=24, pass_spp=8, tile=13, devices=2, progress=False)
    out[name] = {
        "same": bool(np.array_equal(one.rgb, two.rgb) and np.array_equal(one.variance, two.variance)
                     and all(np.array_equal(one.stats[k], two.stats[k]) for k in one.stats)),
        "finite": bool(np.isfinite(np.asarray(two.rgb)).all()),
    }
try:
    render(load_scene("cornell-box", resolution=(4, 4)), MC(), spp=2, key=jax.random.key(0), devices=3)
except jaxmcv.RenderError as e:
    out["refusal"] = str(e)
from jaxmcv.geometry import _embree
if _embree.available():   # host callbacks on 2 CPU devices deadlock in JAX: one device, or a refusal
    sc = load_scene("cornell-box", resolution=(16, 16), tracer="embree")
    try:
        render(sc, MC(), spp=64, key=jax.random.key(0), devices=2)
    except jaxmcv.RenderError as e:
        out["embree_refusal"] = str(e)
    img = render(sc, MC(), spp=64, key=jax.random.key(0), tile=256)   # 16384 rays a callback: hung on 2 devices
    out["embree_default_finite"] = bool(np.isfinite(np.asarray(img.rgb)).all())
print("RESULT " + json.dumps(out))
"""


@pytest.fixture(scope="module")
def two_devices():
    env = dict(os.environ, JAX_PLATFORMS="cpu",
               XLA_FLAGS=(os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2"))
    r = subprocess.run([sys.executable, "-c", _SCRIPT], capture_output=True, text=True, env=env, timeout=900)
    assert r.returncode == 0, r.stderr[-4000:]
    line = [ln for ln in r.stdout.splitlines() if ln.startswith("RESULT ")]
    assert line, r.stdout[-2000:] + r.stderr[-2000:]
    return json.loads(line[-1][len("RESULT "):])


@pytest.mark.parametrize("name", ["mc", "mcv"])
def test_two_devices_give_the_one_device_image(two_devices, name):
    got = two_devices[name]
    assert got["finite"]
    assert got["same"], f"{name}: the 2-device image differs from the 1-device one"


def test_more_devices_than_there_are_is_refused(two_devices):
    assert "devices must be an integer 1 .. 2" in two_devices["refusal"] and "got 3" in two_devices["refusal"]


def test_embree_renders_on_one_of_several_cpu_devices(two_devices):
    """JAX's pure_callback moves each device's operands to the first CPU device, so two devices in
    Embree callbacks at once wait for each other forever: the default is one device, and asking for
    two is refused with the reason (`_rendering.resolve_devices`)."""
    if "embree_default_finite" not in two_devices:
        pytest.skip("embreex is not installed (pip install 'jaxmcv[embree]')")
    assert two_devices["embree_default_finite"]
    assert "embree tracer renders on one CPU device" in two_devices["embree_refusal"]
    assert "tracer='jax'" in two_devices["embree_refusal"]


def test_one_device_here_and_its_errors(capsys):
    """In this (1-device) process the default is the one device, and a bad count names the argument."""
    scene = jaxmcv.load_scene("cornell-box", resolution=(4, 4))
    with pytest.raises(jaxmcv.RenderError, match=r"devices must be an integer 1 \.\. 1"):
        jaxmcv.render(scene, jaxmcv.MC(sampler="independent"), spp=2, key=jax.random.key(0), devices=2)
    with pytest.raises(jaxmcv.RenderError, match="devices must be"):
        jaxmcv.render(scene, jaxmcv.MC(sampler="independent"), spp=2, key=jax.random.key(0), devices=0)
    from jaxmcv.cli import main

    assert main(["render", "cornell-box", "--resolution", "4x4", "--spp", "2", "--devices", "2", "--out", "x.exr"]) == 2
    assert "--devices: must be an integer 1 .. 1" in capsys.readouterr().err
