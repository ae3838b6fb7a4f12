"""The package's layers point one way: every import inside jaxmcv (at module level or in a function)
goes to a unit of a lower layer, or within its own unit. The layers, bottom up, are those of
`jaxmcv.model`'s docstring; the command-line units (cli, compare, demo) sit on top."""

import ast
import pathlib

import jaxmcv

ROOT = pathlib.Path(jaxmcv.__file__).parent
LAYERS = [
    {"errors", "_argtypes", "_xla", "__init__"},
    {"colour", "distributed", "interrupt", "io", "metrics", "model", "sampling", "_exported", "_fingerprint"},
    {"bsdf", "geometry", "lights"},
    {"scene", "integrand"},
    {"estimators"},
    {"_rendering"},
    {"progressive", "pilot"},
    {"tuning", "_sweeping", "compile_cache", "viewer"},
    {"demo"},
    {"compare"},
    {"cli"},
    {"__main__"},
]
RANK = {u: i for i, layer in enumerate(LAYERS) for u in layer}


def _unit(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "__init__"


def _imports(path: pathlib.Path):
    rel = path.relative_to(ROOT.parent).with_suffix("")
    module = ".".join(rel.parts[:-1] if rel.name == "__init__" else rel.parts)
    package = module if rel.name == "__init__" else module.rsplit(".", 1)[0]
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            names = [target] if node.module else [f"{target}.{a.name}" for a in node.names]
        elif isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        else:
            continue
        for name in names:
            if name == "jaxmcv" or name.startswith("jaxmcv."):
                yield module, node.lineno, name


def test_every_unit_has_a_layer():
    units = {_unit(".".join(p.relative_to(ROOT.parent).with_suffix("").parts)) for p in ROOT.rglob("*.py")}
    assert units - set(RANK) == set(), "add the new unit to LAYERS"


def test_imports_point_down():
    bad = []
    for path in ROOT.rglob("*.py"):
        for module, line, target in _imports(path):
            a, b = _unit(module), _unit(target)
            if a == b or target in ("jaxmcv", "jaxmcv.__version__"):
                continue
            if RANK[b] >= RANK[a]:
                bad.append(f"{path.relative_to(ROOT.parent)}:{line}: {module} imports {target}")
    assert not bad, "imports that point up or sideways:\n" + "\n".join(bad)
