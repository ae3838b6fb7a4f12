"""Every scene of ../shared/scenes/corpus (Bitterli's pbrt-v4 conversions) loads, and renders 8x8
at 4 spp with MC, RMC and MCV to finite images, with the lights its file defines.

The light count is checked against the file's own text: each AreaLightSource block makes at least
one light, and a scene whose file defines other lights (LightSource: infinite, distant, ...) is
one jaxmcv does not model yet; such a scene must say so (a warning naming the light and "the
scene has no lights"), and is an expected failure until issue 16's lights land. MISSING_FILES.txt
lists the files of a scene too large to ship: each stand-in it names must be there.
"""

from __future__ import annotations

import re

import jax
import numpy as np
import pytest

import jaxmcv
from conftest import SHARED_SCENES

CORPUS = SHARED_SCENES / "corpus"
SCENES = sorted(p.parent.parent.name for p in CORPUS.glob("*/pbrt-v4/scene-v4.pbrt")) if CORPUS.is_dir() else []
ESTIMATORS = {"MC tree": jaxmcv.MC(light_sampler="tree"), "RMC": jaxmcv.RMC(), "MCV": jaxmcv.MCV()}
UNMODELLED = ("infinite", "distant", "point", "spot", "goniometric", "projection")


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
    scene = jaxmcv.load_scene(path, resolution=(8, 8))
    assert scene.num_lights >= area_blocks
    warnings = "\n".join(scene.info.warnings)
    missing = CORPUS / name / "MISSING_FILES.txt"
    for line in (missing.read_text().splitlines() if missing.exists() else []):
        if "stand-in" in line:  # "pbrt-v4/textures/x.tga (8x8 mid-grey stand-in; ...)": it is there
            assert (CORPUS / name / line.split(" (")[0].strip()).is_file(), line
    for kind in others:
        assert kind in UNMODELLED, kind
        assert f'LightSource "{kind}" is not supported' in warnings, warnings
    if scene.num_lights == 0:
        assert "the scene has no lights" in warnings
        pytest.xfail(f"{name} is lit only by {', '.join(sorted(set(others)))} lights, which jaxmcv does not "
                     "model yet (issue 16)")
    for est_name, est in ESTIMATORS.items():
        est = est.prepare(scene) if hasattr(est, "prepare") else est
        with np.errstate(all="ignore"):
            out = jaxmcv.render(scene, est, spp=4, key=jax.random.key(1))
        rgb = np.asarray(out.rgb)
        assert rgb.shape == (8, 8, 3) and np.all(np.isfinite(rgb)), (name, est_name)
        assert np.all(np.isfinite(np.asarray(out.variance))), (name, est_name)
        if est_name == "MC tree":  # the CV estimators' pixels may be negative at 4 spp (unbiased, not positive)
            assert np.all(rgb >= 0), name
