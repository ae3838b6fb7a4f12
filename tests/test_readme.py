"""The README's quick start and .ci/run must not drift apart."""

import re

from conftest import REPO


def test_quick_start_is_two_commands_and_ci_runs_the_second():
    readme = (REPO / "README.md").read_text()
    block = re.search(r"## Quick start.*?```sh\n(.*?)```", readme, re.S)
    assert block, "README has no quick-start sh block"
    commands = [line for line in block.group(1).splitlines() if line.strip()]
    assert len(commands) == 2
    assert commands[0].startswith("pip install") and "jaxmcv " in commands[0]
    ci = (REPO / ".ci" / "run").read_text()
    assert commands[1] in ci.splitlines(), "CI must run the README's test command verbatim"


def test_readme_says_why_no_jaxopt():
    readme = (REPO / "README.md").read_text()
    assert "jaxopt" in readme and "not" in readme


def test_every_dotted_name_in_the_readme_is_public_and_imports():
    """Each `jaxmcv.a.b` the README names resolves by importing its modules and reading its
    attributes, with no private (underscore) part: users need no private module for it."""
    import importlib

    names = sorted(set(re.findall(r"\bjaxmcv(?:\.[A-Za-z_]\w*)+", (REPO / "README.md").read_text())))
    assert names, "the README names no jaxmcv.* object"
    for name in names:
        parts = name.split(".")
        assert not any(p.startswith("_") for p in parts), f"the README points into a private module: {name}"
        obj = importlib.import_module(parts[0])
        for i, p in enumerate(parts[1:], 1):
            try:
                obj = getattr(obj, p)
            except AttributeError:
                obj = importlib.import_module(".".join(parts[: i + 1]))
