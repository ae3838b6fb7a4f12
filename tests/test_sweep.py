"""`jaxmcv.sweep`: its table against separately rendered configurations, the calibration's
definition on an estimator whose variance is known exactly, its argument errors, and the vmap
batching rule of the BVH traversal that makes batches of keys cost about a loop."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxmcv
from jaxmcv.errors import RenderError
from jaxmcv.estimators._base import Estimator
from jaxmcv.metrics import EPSILON, outliers, relmse

# The sweep reduces in float32 inside its program, the checks below in float64 from separate
# renders (whose images match the sweep's to float32 rounding: the same `render._render` program
# inside a lax.map); 1e-4 relative bounds that rounding on 8x8x3 pixels with margin.
RTOL = 1e-4


@pytest.fixture(scope="module")
def scene():
    return jaxmcv.load_scene("cornell-box:lights=32", resolution=(4, 4))


@pytest.fixture(scope="module")
def reference(scene):
    """An MC tree render: the same program as the tree configuration's separate renders below."""
    return jaxmcv.render(scene, jaxmcv.MC(light_sampler="tree", sampler="independent"), spp=8, key=jax.random.key(99))


def _keys(n, seed=1):
    return jax.random.split(jax.random.key(seed), n)


def _expected(renders, ref, floor):
    """The row's numbers from K separate renders (the `jaxmcv.sweep` module doc), in float64."""
    x = np.stack([np.asarray(e.rgb, np.float64) for e in renders])
    v = np.stack([np.asarray(e.variance, np.float64) for e in renders])
    rel = np.array([float(relmse(e.rgb, ref)) for e in renders])
    w = 1 / (np.asarray(ref, np.float64) ** 2 + EPSILON)
    est = np.mean(w * v.mean(0))
    emp = np.mean(w * x.var(0, ddof=1))
    # the outlier figures: each render's (jaxmcv.metrics.outliers, in float64), the mean over keys
    outl = [outliers(e.rgb, ref) for e in renders]
    tails = {name: np.mean([getattr(o, name) for o in outl])
             for name in ("worst_pixel_share", "worst_share", "trimmed_relmse")}
    return dict(relmse=rel.mean() - floor, relmse_se=rel.std(ddof=1) / np.sqrt(len(rel)), est_relvar=est,
                emp_relvar=emp, calibration=est / emp, relmse_keys=rel, **tails)


def _check_row(row, expected):
    for name, want in expected.items():
        np.testing.assert_allclose(getattr(row, name), want, rtol=RTOL, err_msg=name)
    assert [o.relmse for o in row.outliers_keys] == list(row.relmse_keys)
    assert all(o.worst_count == 1 for o in row.outliers_keys)  # 0.1% of 16 or 64 pixels: one


def test_static_rows_equal_separate_renders(scene, reference):
    """MC over a static choice (one compile per value): every row's numbers are those of
    `jaxmcv.render` per configuration and key."""
    spp, keys, ref = 8, _keys(3), reference
    floor = float(np.mean(np.asarray(ref.variance, np.float64) / (np.asarray(ref.rgb, np.float64) ** 2 + EPSILON)))
    table = jaxmcv.sweep(scene, jaxmcv.MC(sampler="independent"), spp=spp, keys=keys, static={"light_sampler": ["uniform", "tree"]},
                         reference=ref, progress=False)
    assert [r.static for r in table] == [{"light_sampler": "uniform"}, {"light_sampler": "tree"}]
    assert table.meta["floor"] == pytest.approx(floor) and table.meta["floor_from"] == "its variance estimate"
    for row in table:
        est = jaxmcv.MC(light_sampler=row.static["light_sampler"], sampler="independent")
        renders = [jaxmcv.render(scene, est, spp=spp, key=k) for k in keys]
        _check_row(row, _expected(renders, ref.rgb, floor))
        assert np.isnan(row.fitted) and np.isnan(row.diverged)  # MC fits nothing
        assert row.ms_per_spp > 0 and row.compile_s > 0
    d = table.to_rows()[1]
    assert d["light_sampler"] == "tree" and d["relmse"] == table[1].relmse and "estimator" not in d


@pytest.mark.slow
@pytest.mark.filterwarnings("ignore:MCV order 0 needs")  # most clusters are unfitted at 8 spp: fine here
def test_traced_grid_rows_equal_separate_renders(scene, reference, tmp_path):
    """MCV over a traced grid of floor × threshold (one program): the rows equal separate renders
    of MCV built by its constructor with each grid point's values, fitted fraction included; the
    cluster cap covers every threshold of the grid."""
    from jaxmcv.estimators import resolve_max_clusters

    spp, keys = 8, _keys(2)
    # order 0 (3 samples fit a cluster) and few clusters (4 rep points, cuts of <= 4): CVs fit at 8 spp
    base = dict(solver="ls", order=0, emission_cv=False, rep_points=4, max_cut=4)
    ref = np.asarray(reference.rgb)
    grid = {"floor": [0.02, 0.5], "threshold": [0.02, 0.3]}
    table = jaxmcv.sweep(scene, jaxmcv.MCV(**{"sampler": "independent", **base}).prepare(scene), spp=spp, keys=keys, params=grid, reference=ref,
                         reference_floor=1e-3, progress=False)
    assert [tuple(r.params.values()) for r in table] == [(0.02, 0.02), (0.02, 0.3), (0.5, 0.02), (0.5, 0.3)]
    assert len({r.compile_s for r in table}) == 1  # one program for the grid
    cap = max(resolve_max_clusters(scene, jaxmcv.MCV(**{"sampler": "independent", **base}, threshold=t)) for t in grid["threshold"])
    for row in table:
        est = jaxmcv.MCV(**{"sampler": "independent", **base}, **row.params, max_clusters=cap)
        assert row.estimator.max_clusters == cap
        renders = [jaxmcv.render(scene, est, spp=spp, key=k) for k in keys]
        _check_row(row, _expected(renders, ref, 1e-3))
        fitted = sum(np.sum(e.stats["fitted_clusters"]) for e in renders)
        used = sum(np.sum(np.minimum(e.stats["num_clusters"], est.num_slots(scene))) for e in renders)
        assert 0 < row.fitted == pytest.approx(fitted / used) and row.diverged == 0.0
    table.to_csv(tmp_path / "t.csv")
    assert (tmp_path / "t.csv").read_text().splitlines()[0].startswith("floor,threshold,relmse,relmse_se")
    assert table.to_markdown().count("\n") == len(table) + 1


class UniformMean(Estimator):
    """A toy estimator of known variance: the mean of each pixel's n uniforms u[0] (all three
    channels), with the variance estimate `scale` · 1/(12 n), exact at scale 1."""

    sampler: str = eqx.field(static=True, default="independent")
    scale: jax.Array = eqx.field(default_factory=lambda: jnp.ones((), jnp.float32))

    def init(self, scene, pixels):
        return dict(s=jnp.zeros(pixels.shape), n=jnp.zeros(pixels.shape))

    def accumulate(self, scene, state, pixels, batch):
        m = batch.valid[None, :]
        return dict(s=state["s"] + jnp.sum(jnp.where(m, batch.u[:, :, 0], 0), 1), n=state["n"] + jnp.sum(m, 1))

    def finalize(self, scene, state, pixels):
        mean = jnp.repeat((state["s"] / state["n"])[:, None], 3, 1)
        return mean, jnp.broadcast_to((self.scale / (12 * state["n"]))[:, None], mean.shape), {}


def test_calibration_definition():
    """calibration = ⟨w mean_k v_k⟩ / ⟨w s²_keys⟩: with the exact variance it is 1 up to the
    sampling error of s² (16 keys × 64 pixels: a relative s.d. of √(2/15/64) ≈ 4.6%, tolerance
    15%), scaling the variance estimate scales it exactly, and the est_relvar is the known value."""
    scene = jaxmcv.load_scene("cornell-box:lights=32", resolution=(8, 8))
    spp, half = 8, np.full((8, 8, 3), 0.5, np.float32)
    table = jaxmcv.sweep(scene, UniformMean(), spp=spp, keys=_keys(16), params={"scale": [1.0, 2.0]},
                         reference=half, progress=False)
    one, two = table
    var, w = 1 / (12 * spp), 1 / (0.25 + EPSILON)
    assert one.est_relvar == pytest.approx(var * w, rel=1e-5)  # float32
    assert two.calibration == pytest.approx(2 * one.calibration, rel=1e-5) and two.emp_relvar == one.emp_relvar
    assert one.calibration == pytest.approx(1, abs=0.15)
    assert one.relmse == pytest.approx(var * w, rel=0.15)  # E relMSE against the true mean 0.5
    assert table.meta["floor_from"] == "not given (0)"
    import matplotlib

    matplotlib.use("Agg")
    ax = table.plot("scale", "calibration")
    assert list(ax.lines[0].get_xdata()) == [1.0, 2.0]


def test_half_references_give_the_floor(scene):
    a, b = np.full((4, 4, 3), 0.5, np.float32), np.full((4, 4, 3), 0.7, np.float32)
    table = jaxmcv.sweep(scene, UniformMean(), spp=4, keys=_keys(2), reference=(a, b), progress=False)
    assert table.meta["floor"] == pytest.approx(float(relmse(a, b)) / 4)
    assert table.meta["floor_from"] == "half-split relMSE / 4"
    (row,) = table
    for o in row.outliers_keys:  # 16 pixels: the worst 0.1% is the worst pixel
        assert 1 / 16 <= o.worst_pixel_share <= 1 and o.worst_share == o.worst_pixel_share
        assert 0 < o.trimmed_relmse <= o.relmse * 16 / 15 * (1 + 1e-6)
    assert row.trimmed_relmse == pytest.approx(np.mean([o.trimmed_relmse for o in row.outliers_keys]))
    assert "worst_pixel_share" in table.to_markdown().splitlines()[0] and "%" in table.to_markdown()
    blind = jaxmcv.sweep(scene, UniformMean(), spp=4, keys=_keys(2), progress=False)  # no reference: NaN
    assert all(np.isnan(getattr(blind[0], n)) for n in ("relmse", "worst_pixel_share", "worst_share",
                                                        "trimmed_relmse"))


@pytest.mark.parametrize("kwargs, match", [
    (dict(params={"foo": [1.0]}), r"params: 'foo' is not a parameter of MCV"),
    (dict(params={"order": [0, 1]}), r"params: 'order' is a static field of MCV .* pass it in static="),
    (dict(static={"foo": [1]}), r"static: 'foo' is not an argument of MCV"),
    (dict(static={"lr": [0.1]}), r"static: 'lr' is traced in MCV: pass it in params="),
    (dict(params={"floor": []}), r"params\['floor'\] is empty"),
    (dict(static={"order": []}), r"static\['order'\] is empty"),
    (dict(params={"floor": [2.0]}), r"params\['floor'\]: MCV: floor must be a number in \[0, 1\]"),
    (dict(static={"order": [9]}), r"static \{'order': 9\}: MCV: order=9"),
    (dict(keys=_keys(1)), r"keys: .* at least 2 keys, got 1"),
    (dict(keys=jnp.stack([jax.random.key(0), jax.random.key(0)])), r"keys: key 1 repeats"),
    (dict(keys=[1, 2]), r"keys must be jax.random keys"),
    (dict(spp=1), r"spp=1: the calibration needs"),
    (dict(reference=np.zeros((5, 5, 3))), r"reference has shape \(5, 5, 3\); the scene renders \(4, 4, 3\)"),
    (dict(reference=(np.zeros((4, 4, 3)),)), r"reference: a sequence must be the two halves"),
    (dict(reference_floor=0.1), r"reference_floor was given without a reference"),
])
def test_errors_name_the_argument(scene, kwargs, match):
    args = dict(spp=8, keys=_keys(2), progress=False) | kwargs
    with pytest.raises(RenderError, match=match):
        jaxmcv.sweep(scene, jaxmcv.MCV(sampler="independent"), **args)


def test_errors_for_mc_and_rmc(scene):
    with pytest.raises(RenderError, match=r"'lr' is not a parameter of MC \(its traced parameters: none\)"):
        jaxmcv.sweep(scene, jaxmcv.MC(sampler="independent"), spp=8, keys=_keys(2), params={"lr": [0.1]})
    with pytest.raises(RenderError, match=r"static: 'alpha' is traced in RMC"):
        jaxmcv.sweep(scene, jaxmcv.RMC(sampler="independent"), spp=8, keys=_keys(2), static={"alpha": [1.0]})


def test_rebuild_keeps_the_constructor_arguments():
    from jaxmcv._sweeping import rebuild

    rmc = jaxmcv.RMC(order=2, alpha="optimal", solver="sgd", lr=0.05, sampler="independent")
    new = rebuild(rmc, basis_dims="light")
    assert (new.order, new.alpha_mode, new.solver, new.basis_dims) == (2, "optimal", "sgd", "light")
    assert float(new.lr) == pytest.approx(0.05)
    mcv = jaxmcv.MCV(max_cut=8, floor=0.1, max_clusters=7, sampler="independent")
    new = rebuild(mcv, order=0)
    assert (new.order, new.max_cut, float(new.floor), new.max_clusters) == (0, 8, pytest.approx(0.1), 7)


# ------------------------------------------------------------------------- vmap over keys


def test_vmapped_traversal_folds_into_one_ray_loop(scene):
    """vmap of trace / occluded (once, nested, on another axis) gives the hits of one call per
    batch, through one ray loop over the whole batch (the batching rule folds the vmapped axes
    into the ray axis); a batched BVH takes the generic rule, with the same hits."""
    from jaxmcv.geometry._traverse import traverse

    k1, k2 = jax.random.split(jax.random.key(3))
    o = jnp.array([0.0, 1.0, 3.0]) + 0.1 * jax.random.normal(k1, (2, 3, 50, 3))
    d = jax.random.normal(k2, (2, 3, 50, 3))
    bvh2 = jax.tree_util.tree_map(lambda x: jnp.stack([x, x]), scene.bvh)

    @jax.jit
    def hits(s, bvh2, o, d):
        tr = lambda a, b: jaxmcv.trace(s, a, b).t  # noqa: E731
        oc = lambda a, b: jaxmcv.occluded(s, a, b, 1.5)  # noqa: E731
        flat = (tr(o.reshape(-1, 3), d.reshape(-1, 3)).reshape(o.shape[:-1]),
                oc(o.reshape(-1, 3), d.reshape(-1, 3)).reshape(o.shape[:-1]))
        vmapped = (jax.vmap(jax.vmap(tr))(o, d), jax.vmap(jax.vmap(oc))(o, d),
                   jax.vmap(tr, in_axes=1, out_axes=1)(o[0], d[0]))
        generic = jax.vmap(lambda b, a, c: traverse(b, a, c)[0])(bvh2, o[0, :2], d[0, :2])
        return flat, vmapped, generic, traverse(s.bvh, o[0, :2].reshape(-1, 3), d[0, :2].reshape(-1, 3))[0]

    (t, occ), (t2, o2, t3), t4, t4_flat = hits(scene, bvh2, o, d)
    np.testing.assert_array_equal(t2, t)
    np.testing.assert_array_equal(o2, occ)
    np.testing.assert_array_equal(t3, t[0])
    np.testing.assert_array_equal(t4, t4_flat.reshape(2, 50))
    # One loop over the 3 x 4 rays: its carried outputs are (3 * 4 + 1,), not (3, 4 + 1) as under
    # the generic rule for a batched while loop.
    text = str(jax.make_jaxpr(jax.vmap(lambda a, b: traverse(scene.bvh, a, b)))(o[0, :, :4], d[0, :, :4]))
    assert "f32[13]" in text and "f32[3,5]" not in text
