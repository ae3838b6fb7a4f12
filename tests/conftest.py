"""Shared test fixtures: where the public scenes are, and a skip when they are absent."""

from __future__ import annotations

import os
from pathlib import Path

# A precaution: XLA:CPU's multi-threaded Eigen pool can wedge a computation forever (reported
# upstream, jax-ml/jax#25861 and PyAutoFit#1528, where this flag is the workaround). The hang seen
# here in tests/test_mcv.py turned out to be another one (concurrent jaxlib LAPACK custom calls;
# the solves no longer use LAPACK, see _regression._cholesky); the flag stays, at a measured cost of +7%
# on a 64-spp light-tree render and 0% on MCV. It must be set before jax starts its backend;
# subprocesses inherit it.
if "xla_cpu_multi_thread_eigen" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_cpu_multi_thread_eigen=false").strip()
# The suite is compile-bound (tiny images, many programs): LLVM's optimisation level 0 cuts its
# compile time by a quarter to a third (measured on tests/test_rmc.py, test_progressive.py and
# test_tune.py) and changes no result a test checks: the programs' semantics are their HLO, which
# XLA optimises as before; the level only changes how well LLVM's machine code runs. Subprocesses
# inherit it. A user's renders and the benchmarks compile at XLA's default level.
if "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ["XLA_FLAGS"] + " --xla_backend_optimization_level=0").strip()

# XLA:CPU's emitters per xdist worker (the CI budget). The suite is compile-bound, and the legacy
# (elemental IR) emitters halve XLA's backend compile time (`fast_compile_env`), but between two
# programs of different shapes they differ by up to 1 ulp where the library promises, and the
# EXACT modules check, identical images. So worker gw0 keeps XLA's default fusion emitters and
# runs the EXACT modules first (`pytest_xdist_make_scheduler` below), and every other worker
# compiles with the legacy emitters and never takes an EXACT module; the other modules pass under
# either (their checks are tolerances, or identities within one program). A run without xdist, or
# JAXMCV_TEST_EMITTERS=fusion, uses the default emitters everywhere; JAXMCV_TEST_EMITTERS=legacy
# the legacy ones everywhere (how the list below was found: the modules that fail with them).
# test_trace passes under both but is here for time: its BVH loops run 4x slower with the legacy
# emitters (118 s against 28 s), far more than their compile saves.
EXACT = frozenset({
    "tests/test_cluster_cache.py", "tests/test_devices.py", "tests/test_distributed.py",
    "tests/test_emitter_sampling.py", "tests/test_exported.py", "tests/test_light_select.py",
    "tests/test_mcv_blocks.py", "tests/test_progressive.py", "tests/test_registry.py", "tests/test_render_mc.py",
    "tests/test_resume_identity.py", "tests/test_sweep.py", "tests/test_trace.py",
})
_EMITTERS = os.environ.get("JAXMCV_TEST_EMITTERS", "")


def pytest_configure_node(node):
    """(xdist controller) Each worker's emitters, sent in its workerinput: legacy on every worker but
    gw0 of a ``--dist loadfile`` run, whose scheduler (below) keeps the EXACT modules off them."""
    legacy = node.config.getvalue("dist") == "loadfile" and node.gateway.id != "gw0"
    node.workerinput["jaxmcv_emitters"] = _EMITTERS or ("legacy" if legacy else "fusion")


def pytest_configure(config):
    """The emitters of this process (comment above `EXACT`): what the controller sent a worker, or
    JAXMCV_TEST_EMITTERS. Before any test module is collected, so before JAX starts its backend
    (it reads XLA_FLAGS then)."""
    emitters = getattr(config, "workerinput", {}).get("jaxmcv_emitters", _EMITTERS)
    if emitters == "legacy" and "xla_cpu_use_fusion_emitters" not in os.environ["XLA_FLAGS"]:
        os.environ["XLA_FLAGS"] += " --xla_cpu_use_fusion_emitters=false"


# The CLI's persistent compilation cache (jaxmcv.compile_cache) goes to a folder of this test
# session, not the user's ~/.cache (the CLI tests run main() in this process; subprocesses inherit it).
if "JAXMCV_COMPILE_CACHE" not in os.environ:
    import tempfile

    os.environ["JAXMCV_COMPILE_CACHE"] = tempfile.mkdtemp(prefix="jaxmcv-test-xla-")

# Every test uses that cache, from the first compile on (JAX reads the setting then), so a program
# that several tests build (the same estimator and scene; again after `_release_compiled_programs`
# drops the in-memory caches at each module's end, or in the other xdist worker) compiles once per
# session. Before, only a worker that had run an in-process CLI test had it.
import jax  # noqa: E402

jax.config.update("jax_compilation_cache_dir", os.environ["JAXMCV_COMPILE_CACHE"])

import pytest  # noqa: E402


def pytest_xdist_make_scheduler(config, log):
    """With ``--dist loadfile`` and JAXMCV_TEST_EMITTERS unset: the EXACT modules only on gw0 (the
    fusion emitters' worker, which takes them first and then any module), every other worker only
    the other modules (module doc above `EXACT`); otherwise xdist's own scheduler."""
    if config.getvalue("dist") != "loadfile" or _EMITTERS:
        return None
    from xdist.scheduler import LoadFileScheduling

    class ByEmitters(LoadFileScheduling):
        def _assign_work_unit(self, node):
            exact_node = node.gateway.id == "gw0"
            scopes = list(self.workqueue)
            pick = next((sc for sc in scopes if (sc in EXACT) == exact_node), None)
            if pick is None:
                if not exact_node:          # only EXACT modules are left: this worker is done
                    node.shutdown()
                    return
                pick = scopes[0]
            work_unit = self.workqueue.pop(pick)
            self.workqueue[pick] = work_unit
            self.workqueue.move_to_end(pick, last=False)
            super()._assign_work_unit(node)

    return ByEmitters(config, log)


@pytest.fixture(scope="module", autouse=True)
def _release_compiled_programs():
    """Drop JAX's caches after each test module. Every compiled render keeps its code mapped (about
    1200 memory mappings for an MCV render) until the caches let go of it, and one xdist worker runs
    many modules: past vm.max_map_count (65530 by default) LLVM fails with "Cannot allocate memory"
    and the process crashes (seen in benchmarks/mcv.py after about 50 programs)."""
    yield
    import gc

    import jax

    jax.clear_caches()
    gc.collect()


def fast_compile_env(**extra: str) -> dict:
    """os.environ for a subprocess whose checks are tolerances, not bit-for-bit identities between
    programs: XLA:CPU's legacy (elemental IR) emitters instead of its MLIR fusion emitters, the same
    fusions of the same HLO emitted to LLVM IR directly, which halves XLA's backend compile time
    (jax 0.10.2, a 4x4 cornell-box:lights=32 MCV render: backend compile 9.4 -> 4.4 s, the first call
    11.6 -> 6.3 s, the image bit for bit the same). Not for the whole suite: between two programs of
    different shapes (tile sizes, device counts, a cached and an uncached render) the legacy emitters
    differ by up to 1 ulp in some pixel-channels (measured: 82 of 768 in a 16x16 MC render at tiles 256
    and 128), where the library promises, and tests check, identical images."""
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_cpu_use_fusion_emitters" not in flags:
        flags = (flags + " --xla_cpu_use_fusion_emitters=false").strip()
    return dict(os.environ, XLA_FLAGS=flags, **extra)


REPO = Path(__file__).resolve().parents[1]
SHARED_SCENES = REPO.parent / "shared" / "scenes"


def shared_scene(*parts: str) -> Path:
    """Path of a public scene file; skips the test (with the reason) when it is absent."""
    path = SHARED_SCENES.joinpath(*parts)
    if not path.exists():
        pytest.skip(f"public scene {path} not found: the public scenes live in ../shared/scenes "
                    "next to the clone (Bitterli's rendering resources); CI has them")
    return path


def glossy_scene():
    """A rough conductor floor and a diffuse wall under a sphere light and a triangle light.

    The camera sees the floor's glossy highlight but no light directly. Roughness 0.1 keeps light
    sampling's variance finite enough for a mean test; on Veach-MIS's
    alpha-0.005 plates the light-sampled estimator is so heavy-tailed (single samples of 4e4 for a
    pixel value of 0.16) that its sample variance is no basis for a test.
    """
    import numpy as np

    from jaxmcv.scene import RawCamera, RawMaterial, RawMesh, RawScene, RawSphere, build_scene, look_at

    floor = RawMesh(np.array([[-3, 0, -3], [3, 0, -3], [3, 0, 3], [-3, 0, 3]], float), np.array([[0, 2, 1], [0, 3, 2]]), 0)
    wall = RawMesh(np.array([[-3, 0, -2], [3, 0, -2], [3, 3, -2], [-3, 3, -2]], float), np.array([[0, 1, 2], [0, 2, 3]]), 1)
    tri = RawMesh(np.array([[-1.5, 1.5, -1.0], [-0.5, 1.5, -1.0], [-1.0, 1.5, 0.0]], float), np.array([[0, 1, 2]]), 1,
                  emission=(2.0, 3.0, 4.0))
    mats = [RawMaterial("conductor", name="metal", alpha=(0.1, 0.1), eta=(0.2, 0.9, 1.1), k=(3.9, 2.4, 2.1)),
            RawMaterial("diffuse", name="wall", reflectance=(0.6, 0.6, 0.6))]
    cam = RawCamera(look_at((0, 0.8, 3), (0.3, 0, -0.3), (0, 1, 0)), 30.0, (12, 8))
    return build_scene(RawScene([floor, wall, tri], mats, cam, spheres=[RawSphere((1.0, 1.2, -0.5), 0.2, 1, emission=(20.0, 20.0, 20.0))],
                                source="glossy-test"))
