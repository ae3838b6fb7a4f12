"""Every scene of ../shared/scenes/corpus (Bitterli's pbrt-v4 conversions) loads, and renders 8x8
at 4 spp with MC and MCV to finite images, with the lights its file defines. (RMC is not rendered
here: its samples are MC's, with MC's scene code, and its fit does not depend on the scene; the
CI budget.)

The light count is checked against the file's own text: each AreaLightSource block makes at least
one area light, and each infinite, distant, point or spot LightSource one light of
`Scene.extra_lights`; MCV makes each of those a cluster of its own (the sky/sun-lit scenes
dining-room, material-testball and teapot; the last two have no area light). MISSING_FILES.txt lists the files of a scene too large to ship: each stand-in it names must be
there, and a scene that needs a file listed as absent must be refused naming that file.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import jaxmcv
from conftest import SHARED_SCENES, fast_compile_env
from jaxmcv.errors import SceneError

CORPUS = SHARED_SCENES / "corpus"
SCENES = sorted(p.parent.parent.name for p in CORPUS.glob("*/pbrt-v4/scene-v4.pbrt")) if CORPUS.is_dir() else []
ESTIMATORS = {"MC tree": jaxmcv.MC(light_sampler="tree", sampler="independent"), "MCV": jaxmcv.MCV(sampler="independent")}
MODELLED = ("infinite", "distant", "point", "spot")


_RENDER_SCRIPT = r"""
import json, sys
import jax, numpy as np, jaxmcv
scene = jaxmcv.load_scene(sys.argv[1], resolution=(8, 8))
ESTIMATORS = {"MC tree": jaxmcv.MC(light_sampler="tree"), "MCV": jaxmcv.MCV()}
renders = {}
for est_name, est in ESTIMATORS.items():
    out = jaxmcv.render(scene, est.prepare(scene), spp=4, key=jax.random.key(1))
    renders[est_name] = dict(rgb=np.asarray(out.rgb, float).tolist(), variance=np.asarray(out.variance, float).tolist(),
                             num_clusters=np.asarray(out.stats["num_clusters"]).tolist() if est_name == "MCV" else None)
extra = scene.extra_lights
print(json.dumps(dict(num_lights=int(scene.num_lights), extra=extra.count if extra is not None else 0, renders=renders)))
"""


def _file(name):
    return CORPUS / name / "pbrt-v4" / "scene-v4.pbrt"


def _lights_in_file(text: str):
    """(number of AreaLightSource blocks, kinds of the other LightSource directives)."""
    text = re.sub(r"#[^\n]*", "", text)
    return len(re.findall(r'\bAreaLightSource\s+"', text)), re.findall(r'(?<!Area)\bLightSource\s+"(\w+)"', text)


def test_the_corpus_is_there():
    if not CORPUS.is_dir():
        pytest.skip(f"{CORPUS} not found: the corpus lives in ../shared/scenes/corpus next to the clone; CI has it")
    assert len(SCENES) >= 8, SCENES


@pytest.mark.slow
@pytest.mark.scenes
@pytest.mark.parametrize("name", SCENES or ["(none)"])
def test_corpus_scene_loads_and_renders(name):
    if not SCENES:
        pytest.skip(f"{CORPUS} not found: the corpus lives in ../shared/scenes/corpus next to the clone; CI has it")
    path = _file(name)
    area_blocks, others = _lights_in_file(path.read_text(errors="replace"))
    missing = CORPUS / name / "MISSING_FILES.txt"
    listed = missing.read_text().splitlines() if missing.exists() else []
    for line in listed:
        if "stand-in" in line:  # "pbrt-v4/textures/x.tga (8x8 mid-grey stand-in; ...)": it is there
            assert (CORPUS / name / line.split(" (")[0].strip()).is_file(), line
    absent = [Path(line.split(" (")[0].strip()).name.removesuffix(".xz") for line in listed if "(absent)" in line]
    needed = [a for a in absent if a in path.read_text(errors="replace")]
    if needed:  # the scene names a file that is not shipped: refused, naming it
        with pytest.raises(SceneError, match=re.escape(needed[0]) + " not found"):
            jaxmcv.load_scene(path, resolution=(8, 8))
        return
    # Loading and the two renders run in a subprocess with XLA's faster-compiling legacy emitters
    # (conftest.fast_compile_env: these checks are shapes, finiteness and signs, not bit-for-bit
    # identities); it returns the renders' arrays, checked here as before.
    proc = subprocess.run([sys.executable, "-c", _RENDER_SCRIPT, str(path)], capture_output=True, text=True,
                          env=fast_compile_env(JAX_PLATFORMS="cpu"), timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    got = json.loads(proc.stdout.strip().splitlines()[-1])
    assert got["num_lights"] >= area_blocks
    assert all(kind in MODELLED for kind in others), others
    assert got["extra"] == len(others), (others, got["extra"])
    for est_name in ESTIMATORS:
        out = got["renders"][est_name]
        rgb = np.asarray(out["rgb"], float)
        assert rgb.shape == (8, 8, 3) and np.all(np.isfinite(rgb)), (name, est_name)
        assert np.all(np.isfinite(np.asarray(out["variance"], float))), (name, est_name)
        if est_name == "MC tree":  # the CV estimators' pixels may be negative at 4 spp (unbiased, not positive)
            assert np.all(rgb >= 0), name
        if est_name == "MCV":  # every pixel has a cluster for each extra light
            E = got["extra"]
            assert np.all(np.asarray(out["num_clusters"]) >= E + (got["num_lights"] > 0)), name
