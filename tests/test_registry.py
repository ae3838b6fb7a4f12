"""A fourth estimator, added the way a newcomer would: one module (`_exposed` below) that subclasses
`Estimator` and registers itself with an option of its own. The CLI, its option checks and
`jaxmcv compare`'s specs then know it with no other change."""

import equinox as eqx
import jax
import numpy as np
import pytest

import jaxmcv
from jaxmcv import io
from jaxmcv.cli import main
from jaxmcv.compare import parse_spec
from jaxmcv.estimators import MC, Estimator, option, register, unregister


# ---------------------------------------------------------------- the newcomer's module


class Exposed(Estimator):
    """Uniform-selection MC scaled by a fixed exposure: the protocol implemented by delegation."""

    exposure: float = eqx.field(static=True, default=1.0)
    sampler: str = eqx.field(static=True, default="independent")

    @property
    def mc(self) -> MC:
        return MC(light_sampler="uniform", sampler=self.sampler)

    def init(self, scene, pixels):
        return self.mc.init(scene, pixels)

    def accumulate(self, scene, state, pixels, batch):
        return self.mc.accumulate(scene, state, pixels, batch)

    def finalize(self, scene, state, pixels):
        rgb, var, stats = self.mc.finalize(scene, state, pixels)
        return rgb * self.exposure, var * self.exposure ** 2, stats


def _register():
    option("exposure", type=float, default=1.0, help="scale of the image (default 1)")
    register("exposed", help="uniform MC times an exposure (a test estimator)", takes=("exposure", "sampler"),
             build=lambda a: Exposed(exposure=a.exposure, sampler=a.sampler))


# ---------------------------------------------------------------- tests


@pytest.fixture
def registered():
    _register()
    yield
    unregister("exposed")


def run(capsys, *argv):
    code = main(list(argv))
    out = capsys.readouterr()
    return code, out.out, out.err


def test_a_registered_estimator_renders_through_the_cli(registered, capsys, tmp_path):
    out = tmp_path / "x.exr"
    code, _, err = run(capsys, "render", "cornell-box", "--resolution", "6x6", "--spp", "8", "--seed", "3",
                       "--estimator", "exposed", "--exposure", "2", "--sampler", "independent", "--out", str(out),
                       "--quiet")
    assert code == 0, err
    # The oracle: the same samples through MC uniform, times the exposure (exact in float: x2).
    scene = jaxmcv.load_scene("cornell-box", resolution=(6, 6))
    ref = jaxmcv.render(scene, MC(light_sampler="uniform", sampler="independent"), spp=8, key=jax.random.key(3)).rgb
    np.testing.assert_array_equal(io.read_exr(out), 2 * np.asarray(ref))


def test_its_options_are_checked_like_the_built_in_ones(registered, capsys, tmp_path):
    code, _, err = run(capsys, "render", "cornell-box", "--spp", "1", "--estimator", "mc", "--exposure", "2",
                       "--out", str(tmp_path / "x.exr"))
    assert code == 2 and "--exposure" in err and "does not apply to --estimator mc" in err
    code, _, err = run(capsys, "render", "cornell-box", "--spp", "1", "--estimator", "exposed", "--order", "2",
                       "--out", str(tmp_path / "x.exr"))
    assert code == 2 and "--order" in err and "--estimator exposed takes --exposure, --sampler" in err


def test_compare_specs_know_it(registered):
    spec = parse_spec("exposed:exposure=3,stratified")
    assert spec.estimator == Exposed(exposure=3.0, sampler="stratified")
    with pytest.raises(jaxmcv.RenderError, match="exposed takes no option 'order'; accepted keys: exposure, sampler"):
        parse_spec("exposed:order=2")


def test_unregistering_removes_it_and_its_own_options(capsys, tmp_path):
    _register()
    unregister("exposed")
    with pytest.raises(SystemExit):   # argparse's own error for an unknown choice
        main(["render", "cornell-box", "--spp", "1", "--estimator", "exposed", "--out", str(tmp_path / "x.exr")])
    assert "invalid choice: 'exposed'" in capsys.readouterr().err
    from jaxmcv.estimators import ESTIMATORS
    from jaxmcv.estimators._registry import OPTIONS

    assert "exposure" not in OPTIONS and set(ESTIMATORS) == {"mc", "rmc", "mcv", "split", "omis"}


def test_registration_errors_name_the_problem():
    with pytest.raises(ValueError, match="'mc' is already registered"):
        register("mc", help="", takes=(), build=lambda a: None)
    with pytest.raises(ValueError, match="undeclared options"):
        register("new", help="", takes=("no_such_option",), build=lambda a: None)
    with pytest.raises(ValueError, match="--sampler is declared twice, differently"):
        option("sampler", choices=("other",))
