"""MCV sized to the sample budget: `budget_clusters`, `prepare(scene, spp=...)`, and the
`UnfittedWarning`s that say when a render fits no CV, or fitted fewer than half of them.

A fit needs min_samples = min_samples_factor · K samples per cluster (and cross-fit half); K is 4
at order 1 with the 3-D "light" basis (1 + 3), 10 at order 2."""

from __future__ import annotations

import warnings

import jax
import numpy as np
import pytest

import jaxmcv
from jaxmcv import MCV
from jaxmcv.cli import main
from jaxmcv.errors import UnfittedWarning

KEY = jax.random.key(4)


@pytest.fixture(scope="module")
def many():
    return jaxmcv.load_scene("cornell-box:lights=1494", resolution=(4, 4))


def test_budget_clusters_is_the_spp_over_what_a_fit_needs():
    assert MCV(order=1, sampler="independent").min_samples == 12
    assert MCV(order=1, sampler="independent").budget_clusters(64) == 5             # 64 // 12
    assert MCV(order=1, cross_fit=True, sampler="independent").budget_clusters(64) == 2  # 64 // 24
    assert MCV(order=2, sampler="independent").budget_clusters(8) == 1              # at least one cluster
    assert MCV(min_samples_factor=0, sampler="independent").budget_clusters(64) is None


def test_prepare_with_spp_caps_the_clusters_and_leaves_the_per_light_regime(many):
    plain, sized = MCV(sampler="independent").prepare(many), MCV(sampler="independent").prepare(many, spp=64)
    assert plain.max_clusters > 5 and sized.max_clusters == 5
    assert MCV(sampler="independent").prepare(many, spp=100_000).max_clusters == plain.max_clusters  # the scene's cap binds
    assert MCV(max_clusters=9, sampler="independent").prepare(many, spp=64).max_clusters == 9          # a cap the user set is kept
    four = jaxmcv.load_scene("lit-plane:lights=4", resolution=(4, 4))
    assert MCV(order=2, sampler="independent").per_light(four)
    moved = MCV(order=2, sampler="independent").prepare(four, spp=64)    # 64 // 30 = 2 clusters < 4 lights
    assert not moved.per_light(four) and moved.max_clusters <= 2
    assert MCV(order=1, sampler="independent").prepare(four, spp=64).per_light(four)  # 64 // 12 = 5 >= 4: stays per light


def _render_recording(scene, est, spp):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", UnfittedWarning)
        r = jaxmcv.render(scene, est, spp=spp, key=KEY)
    return r, [str(w.message) for w in caught if issubclass(w.category, UnfittedWarning)]


def _fitted_share(est, scene, r):
    n = np.minimum(np.asarray(r.stats["num_clusters"]), est.num_slots(scene))
    return np.asarray(r.stats["fitted_clusters"]).sum() / n.sum()


def test_a_budget_that_fits_nothing_says_so_before_rendering(many):
    # render's host-side check warns before its program is built, so tracing the render (lower, no
    # compile or run) runs the same check as a render would, at a small part of its cost
    with pytest.warns(UnfittedWarning, match=r"MCV order 1 needs 12 samples per cluster .* but spp=8 gives at most "
                                             r"8: no CV is fitted"):
        jax.jit(lambda k: jaxmcv.render(many, MCV(sampler="independent"), spp=8, key=k).rgb).lower(KEY)
    with pytest.warns(UnfittedWarning, match="needs 12 samples per cluster and cross-fit half"):
        jax.jit(lambda k: jaxmcv.render(many, MCV(cross_fit=True, sampler="independent"), spp=16, key=k).rgb).lower(KEY)  # at trace time


def test_unfitted_clusters_are_reported_and_sizing_fits_them(many):
    """At 64 spp the ~30 clusters of a pixel of cornell-box:lights=1494 get about 2 samples each,
    below the 12 a fit needs: the render warns with the share fitted. Sized to the budget (5
    clusters, about 13 samples each on average) most are fitted and nothing is said."""
    default = MCV(sampler="independent").prepare(many)
    r, said = _render_recording(many, default, 64)
    share = _fitted_share(default, many, r)
    assert share < 0.5 and len(said) == 1 and f"only {share:.1%} of the" in said[0], said
    sized = MCV(sampler="independent").prepare(many, spp=64)
    r, said = _render_recording(many, sized, 64)
    assert _fitted_share(sized, many, r) >= 0.5 and said == [], said


def test_cli_size_to_budget_needs_spp(capsys, tmp_path):
    code = main(["render", "cornell-box:lights=32", "--estimator", "mcv", "--size-to-budget", "--time", "1",
                 "--out", str(tmp_path / "a.exr")])
    assert code == 2 and "--size-to-budget sizes the clusters to --spp" in capsys.readouterr().err
    # The two renders (two MCV programs, compile-bound) through the CLI in subprocesses with XLA's
    # faster-compiling legacy emitters (conftest.fast_compile_env): what is checked is what they print.
    code, out, err = _cli("render", "cornell-box:lights=1494", "--resolution", "4x4", "--estimator", "mcv",
                          "--size-to-budget", "--spp", "64", "--out", str(tmp_path / "b.exr"), "--quiet")
    assert code == 0, err
    fitted = float(out.split("fitted ")[1].split("%")[0])
    assert fitted >= 50 and "warning" not in err, (out, err)
    code, _, err = _cli("render", "cornell-box:lights=1494", "--resolution", "4x4", "--estimator", "mcv",
                        "--spp", "64", "--out", str(tmp_path / "c.exr"), "--quiet")
    assert code == 0 and "jaxmcv: warning: MCV order 1 needs 12 samples per cluster" in err, err


def _cli(*argv):
    """`jaxmcv` (cli.main) in a subprocess: exit code, stdout, stderr."""
    import subprocess
    import sys

    from conftest import fast_compile_env

    code = f"import sys; from jaxmcv.cli import main; sys.exit(main({list(argv)!r}))"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       env=fast_compile_env(JAX_PLATFORMS="cpu"), timeout=900)
    return r.returncode, r.stdout, r.stderr
