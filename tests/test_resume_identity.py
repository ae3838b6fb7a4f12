"""A resume continues only the same render (issue 29, defects 1 and 2): a checkpoint left by a
killed render is refused once any input file the loader read was edited (pbrt, an included pbrt
file, a PLY, an OBJ/MTL, a texture) or the camera changed, naming what differs; the unedited scene
still resumes. In-process through `render_passes` for each kind of file (one compile per scene),
and once through the installed `jaxmcv` script with a SIGKILL between the runs."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest
from PIL import Image

import jaxmcv
from jaxmcv.errors import RenderError
from jaxmcv.progressive import render_passes

from conftest import fast_compile_env

os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false")

PLY = """ply
format ascii 1.0
element vertex 4
property float x
property float y
property float z
element face 2
property list uchar int vertex_indices
end_header
-1 -1 0
1 -1 0
1 1 0
-1 1 0
3 0 1 2
3 0 2 3
"""

INCLUDED = 'Material "diffuse" "rgb reflectance" [0.5 0.5 0.5]\n'

PBRT = """LookAt 0 0 3  0 0 0  0 1 0
Camera "perspective" "float fov" 45
Film "rgb" "integer xresolution" 8 "integer yresolution" 8
WorldBegin
Include "materials.pbrt"
Texture "t" "spectrum" "imagemap" "string filename" "t.png"
Material "diffuse" "texture reflectance" "t"
Shape "plymesh" "string filename" "floor.ply"
AttributeBegin
AreaLightSource "diffuse" "rgb L" [4 4 4]
Translate 0 0 1.5
Shape "trianglemesh" "point3 P" [-0.3 -0.3 0  0.3 -0.3 0  0.3 0.3 0] "integer indices" [0 2 1]
AttributeEnd
"""

MTL = "newmtl floor\nKd 0.5 0.5 0.5\nmap_Kd t.png\nnewmtl lamp\nKd 0 0 0\nKe 4 4 4\n"
OBJ = """mtllib s.mtl
v -1 0 -1
v 1 0 -1
v 1 0 1
v -1 0 1
vt 0 0
vt 1 0
vt 1 1
vt 0 1
usemtl floor
f 1/1 4/4 3/3 2/2
v -0.3 1 -0.3
v 0.3 1 -0.3
v 0 1 0.3
usemtl lamp
f 5 6 7
"""


def _texture(path: Path, value: int) -> None:
    Image.fromarray(np.full((4, 4, 3), value, np.uint8)).save(path)


def pbrt_scene(folder: Path) -> Path:
    (folder / "floor.ply").write_text(PLY)
    (folder / "materials.pbrt").write_text(INCLUDED)
    _texture(folder / "t.png", 128)
    (folder / "scene.pbrt").write_text(PBRT)
    return folder / "scene.pbrt"


def obj_scene(folder: Path) -> Path:
    (folder / "s.mtl").write_text(MTL)
    (folder / "s.obj").write_text(OBJ)
    _texture(folder / "t.png", 128)
    return folder / "s.obj"


def _edit(path: Path, old: str, new: str) -> None:
    text = path.read_text()
    assert old in text, (path, old)
    path.write_text(text.replace(old, new, 1))


PBRT_EDITS = {
    "pbrt": lambda f: _edit(f / "scene.pbrt", "[4 4 4]", "[40 40 40]"),
    "included pbrt": lambda f: _edit(f / "materials.pbrt", "0.5 0.5 0.5", "0.25 0.5 0.5"),
    "ply": lambda f: _edit(f / "floor.ply", "1 1 0\n", "1 1 0.1\n"),
    "texture": lambda f: _texture(f / "t.png", 64),
}
OBJ_EDITS = {
    "obj": lambda f: _edit(f / "s.obj", "v 0 1 0.3", "v 0 1 0.35"),
    "mtl": lambda f: _edit(f / "s.mtl", "Ke 4 4 4", "Ke 40 4 4"),
    "texture": lambda f: _texture(f / "t.png", 64),
}


def _render(path: Path, ckpt: Path, **load):
    """16 spp in passes of 8 with a checkpoint after the first, left behind as by a kill (the
    caller of `render_passes` deletes it once its outputs are written)."""
    scene = jaxmcv.load_scene(path, resolution=(8, 8), **load)
    return render_passes(scene, jaxmcv.MC(light_sampler="tree", sampler="independent"), key=jax.random.key(0), spp=16, pass_spp=8,
                         progress=False, checkpoint=ckpt, checkpoint_every=0.0, config={"scene": str(path)})


@pytest.mark.parametrize("make, edits", [(pbrt_scene, PBRT_EDITS), (obj_scene, OBJ_EDITS)], ids=["pbrt", "obj"])
def test_an_edited_input_file_is_refused_on_resume(tmp_path, make, edits):
    for kind, edit in edits.items():   # one folder, written afresh for each edit: one compile
        path = make(tmp_path)
        ckpt = tmp_path / "r.partial.npz"
        first = _render(path, ckpt)
        assert ckpt.exists()
        again = _render(path, ckpt)            # unedited: resumes, to the same image
        np.testing.assert_array_equal(again.rgb, first.rgb)
        edit(tmp_path)
        with pytest.raises(RenderError, match=r"another render \(the scene's content .*differ"):
            _render(path, ckpt)
        ckpt.unlink()


def test_another_camera_is_refused_on_resume(tmp_path):
    path = obj_scene(tmp_path)
    ckpt = tmp_path / "r.partial.npz"
    view = dict(eye=[0, 2, 3], target=[0, 0, 0], up=[0, 1, 0])
    _render(path, ckpt, camera=view)
    with pytest.raises(RenderError, match="the scene's content"):
        _render(path, ckpt, camera=dict(view, fov=30))
    with pytest.raises(RenderError, match="the scene's content"):
        _render(path, ckpt, camera=dict(view, eye=[0, 2, 3.5]))


def _command() -> list[str]:
    script = Path(sys.executable).with_name("jaxmcv")
    return [str(script)] if script.exists() else [sys.executable, "-m", "jaxmcv.cli"]


def _killed_render(args: list[str], ckpt: Path, env: dict) -> None:
    """Start a long render, SIGKILL it once its checkpoint exists."""
    proc = subprocess.Popen(_command() + args, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=env)
    deadline = time.monotonic() + 240
    while not ckpt.exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    _, err = proc.communicate(timeout=60)
    assert ckpt.exists(), err


@pytest.mark.slow
def test_cli_resume_after_editing_the_scene_or_the_view_is_refused(tmp_path):
    """The user's path: `jaxmcv render` killed, the pbrt file's light made 10x brighter (or, for an
    OBJ, --look-at or --fov changed), the same command again: a one-line refusal naming the
    checkpoint and what differs, not a render that mixes the two (0.409x the new image before)."""
    # XLA's faster-compiling legacy emitters (conftest.fast_compile_env): what is checked is a refusal
    env = fast_compile_env(PYTHONUNBUFFERED="1", JAXMCV_COMPILE_CACHE=str(tmp_path / "xla"))
    path = pbrt_scene(tmp_path)
    out = tmp_path / "a.exr"
    ckpt = Path(str(out) + ".partial.npz")
    args = ["render", str(path), "--spp", str(1 << 20), "--pass-spp", "16", "--checkpoint-every", "0",
            "--out", str(out), "--quiet"]
    _killed_render(args, ckpt, env)
    PBRT_EDITS["pbrt"](tmp_path)
    r = subprocess.run(_command() + args, capture_output=True, text=True, env=env, timeout=240)
    assert r.returncode == 2, r.stderr
    assert r.stderr.startswith(f"jaxmcv: error: {ckpt}: this checkpoint belongs to another render (the scene's "
                               "content"), r.stderr
    assert r.stderr.count("\n") == 1 and "Traceback" not in r.stderr, r.stderr
    assert not out.exists()

    ckpt.unlink()
    obj = obj_scene(tmp_path)
    view = ["--look-at", "0,2,3,0,0,0,0,1,0"]
    args = ["render", str(obj), "--resolution", "8x8", "--spp", str(1 << 20), "--pass-spp", "16",
            "--checkpoint-every", "0", "--out", str(out), "--quiet"]
    _killed_render(args + view, ckpt, env)
    for other in (["--look-at", "0,2,3.5,0,0,0,0,1,0"], view + ["--fov", "30"]):
        r = subprocess.run(_command() + args + other, capture_output=True, text=True, env=env, timeout=240)
        assert r.returncode == 2 and "the scene's content" in r.stderr, r.stderr
