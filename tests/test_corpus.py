"""Every scene of ../shared/scenes/corpus (Bitterli's pbrt-v4 conversions) loads, and renders 8x8
at 4 spp with MC, RMC and MCV to finite images, with the lights its file defines.

The light count is checked against the file's own text: each AreaLightSource block makes at least
one area light, and each infinite, distant, point or spot LightSource one light of
`Scene.extra_lights`; MCV makes each of those a cluster of its own (the sky/sun-lit scenes
dining-room, material-testball and teapot; the last two have no area light). MISSING_FILES.txt lists the files of a scene too large to ship: each stand-in it names must be
there, and a scene that needs a file listed as absent must be refused naming that file.
"""

from __future__ import annotations

import re
from pathlib import Path

import jax
import numpy as np
import pytest

import jaxmcv
from conftest import SHARED_SCENES
from jaxmcv.errors import SceneError

CORPUS = SHARED_SCENES / "corpus"
SCENES = sorted(p.parent.parent.name for p in CORPUS.glob("*/pbrt-v4/scene-v4.pbrt")) if CORPUS.is_dir() else []
ESTIMATORS = {"MC tree": jaxmcv.MC(light_sampler="tree"), "RMC": jaxmcv.RMC(), "MCV": jaxmcv.MCV()}
MODELLED = ("infinite", "distant", "point", "spot")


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
    scene = jaxmcv.load_scene(path, resolution=(8, 8))
    assert scene.num_lights >= area_blocks
    assert all(kind in MODELLED for kind in others), others
    extra = scene.extra_lights
    assert (extra.count if extra is not None else 0) == len(others), (others, extra)
    for est_name, est in ESTIMATORS.items():
        est = est.prepare(scene)
        out = jaxmcv.render(scene, est, spp=4, key=jax.random.key(1))
        rgb = np.asarray(out.rgb)
        assert rgb.shape == (8, 8, 3) and np.all(np.isfinite(rgb)), (name, est_name)
        assert np.all(np.isfinite(np.asarray(out.variance))), (name, est_name)
        if est_name == "MC tree":  # the CV estimators' pixels may be negative at 4 spp (unbiased, not positive)
            assert np.all(rgb >= 0), name
        if est_name == "MCV":  # every pixel has a cluster for each extra light
            E = extra.count if extra is not None else 0
            assert np.all(np.asarray(out.stats["num_clusters"]) >= E + (scene.num_lights > 0)), name
