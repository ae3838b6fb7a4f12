"""Control variates on a heavy-tailed integrand (issue 30): the CV estimators must not turn a rare
huge sample into a larger error, and stay unbiased.

The tail is injected: one of the Cornell box's 40 emitters is made 300x brighter, and lights are
selected uniformly, so a pixel's samples are mostly small with a rare one about 300x the others
(at 64 spp a pixel meets that light 1.6 times on average: the tail decides its error). The
comparisons use the *same samples*: RMC (its default cross-fitted form with the fit test) against
MC with the same light sampler and key (RMC adds its CV to MC's samples), so any difference is the
CV's doing. MCV against MCV with alpha = 0 (the
same allocation and samples) is measured by benchmarks/fireflies.py rather than here: at this
budget only ~7% of its clusters have the samples for a fit, so it equals its plain mean to the
last digit (1.00x), and the pair cost a minute of the suite.
"""

from __future__ import annotations

import dataclasses
import os

import jax
import numpy as np
import pytest

import jaxmcv
from jaxmcv.colour import luminance
from jaxmcv.scene._build import build_scene
from jaxmcv.scene._load import load_raw

os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false")

SPP, KEYS, BRIGHT = 64, 8, 300.0
EPS = 1e-2   # relMSE's epsilon on this scene's scale (its mean luminance is about 0.1-0.5)


@pytest.fixture(scope="module")
def scene():
    raw = load_raw("cornell-box:lights=40", resolution=(16, 16))
    first = next(i for i, m in enumerate(raw.meshes) if m.emission is not None)
    m = raw.meshes[first]
    raw.meshes[first] = dataclasses.replace(m, emission=tuple(BRIGHT * v for v in m.emission))
    return build_scene(raw, resolution=(16, 16))


@pytest.fixture(scope="module")
def reference(scene):
    """MC with power selection (which takes the bright light in proportion: no tail), 8192 spp."""
    imgs = [np.asarray(jaxmcv.render(scene, jaxmcv.MC(light_sampler="power", sampler="independent"), spp=4096,
                                     key=jax.random.key(7000 + i)).rgb) for i in range(2)]
    return np.asarray(luminance(np.mean(imgs, 0)), np.float64)


def _errors(scene, est, ref):
    """(keys, pixels) squared relative errors and (keys,) image mean luminances, keys 0..KEYS-1."""
    est = est.prepare(scene)
    err, means = [], []
    for k in range(KEYS):
        Y = np.asarray(luminance(jaxmcv.render(scene, est, spp=SPP, key=jax.random.key(k)).rgb), np.float64)
        err.append(((Y - ref) ** 2 / (ref ** 2 + EPS)).ravel())
        means.append(Y.mean())
    return np.asarray(err), np.asarray(means)


PAIRS = {
    "RMC O1 / MC": (jaxmcv.RMC(order=1, light_sampler="uniform", sampler="independent"), jaxmcv.MC(light_sampler="uniform", sampler="independent")),
}


@pytest.mark.slow
@pytest.mark.parametrize("pair", list(PAIRS))
def test_cvs_do_not_amplify_a_heavy_tail(scene, reference, pair):
    cv, plain = PAIRS[pair]
    e_cv, m_cv = _errors(scene, cv, reference)
    e_plain, m_plain = _errors(scene, plain, reference)
    worst = np.argsort(e_plain.ravel())[-max(1, e_plain.size // 100):]
    print(f"{pair}: relMSE {e_cv.mean():.3e} / {e_plain.mean():.3e}; worst 1% {e_cv.ravel()[worst].sum():.3e} / "
          f"{e_plain.ravel()[worst].sum():.3e}; max {e_cv.max():.3e} / {e_plain.max():.3e}")
    # The image: the CV's relMSE at most 1.25x the plain estimate's on the same samples. An LS fit
    # with an intercept moves the estimate by -c'·mean(φ') from the plain mean; a spike of size H
    # among n samples pulls c' by about (H/n) A⁻¹ φ'(u*), so the estimate's deviation from the
    # spike is (H/n)(1 + O(‖φ'‖ √(K/n))) with ‖φ'‖² ≤ 7 (order 1, 2-3 dims) and n ≥ 3K: within ~±0.5
    # of the plain mean's deviation per pixel, and the image average of those factors is near 1.
    assert e_cv.mean() <= 1.25 * e_plain.mean(), (e_cv.mean(), e_plain.mean())
    # The worst pixels of the plain estimate (top 1% over all keys): the CV's squared error there,
    # summed, at most 2.25x the plain one's (the per-pixel factor 1.5 above, squared).
    assert e_cv.ravel()[worst].sum() <= 2.25 * e_plain.ravel()[worst].sum()
    # No pixel's CV error beyond 10x the largest plain error of the image (a firefly made larger).
    assert e_cv.max() <= 10 * e_plain.max(), (e_cv.max(), e_plain.max())
    # Unbiased: the image means over the keys agree with the reference's within 4 standard errors
    # of the keys' spread (4: a heavy tail makes the 8-key standard error itself uncertain, by a
    # factor of about 1/sqrt(2 * 7) ≈ 0.27 for a normal spread and more here).
    for m in (m_cv, m_plain):
        se = m.std(ddof=1) / np.sqrt(KEYS)
        assert abs(m.mean() - reference.mean()) <= 4 * se + 1e-3 * reference.mean(), (m.mean(), reference.mean(), se)
