"""The package's layers: a module imports only from its own layer and the ones below.

    errors, validate, realtime, outputs, logs,
    extras (optional dependencies), __version__   the base
    models                                        pure model math
    control                                       pure control math (no I/O, no clocks)
    drivers                                       real devices
    sim_devices                                   the doubles and simulators
    bridge                                        the site daemon
    analysis, offline                             the bridge's records and the scenarios (offline may read analysis)
    cli                                           commands
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
BASE = {"errors", "validate", "realtime", "outputs", "logs", "extras", "__version__"}
ALLOWED = {
    "errors": set(), "validate": {"errors"}, "realtime": {"errors"}, "outputs": {"errors"}, "logs": {"errors"},
    "extras": {"errors"},
    "models": BASE,
    "control": BASE | {"models"},
    "drivers": BASE | {"models", "control"},
    "sim_devices": BASE | {"models", "control", "drivers"},
    "bridge": BASE | {"models", "control", "drivers", "sim_devices"},
    "analysis": BASE | {"models", "control", "drivers", "sim_devices", "bridge"},
    "offline": BASE | {"models", "control", "drivers", "sim_devices", "bridge", "analysis"},
    "cli": BASE | {"models", "control", "drivers", "sim_devices", "bridge", "analysis", "offline"},
}


def _imports(path: Path) -> set[str]:
    """The hapbridge subpackages (first component after ``hapbridge.``) a module imports."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        names = []
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
        elif isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        for n in names:
            parts = n.split(".")
            if parts[0] == "hapbridge" and len(parts) > 1:
                out.add(parts[1])
    return out


def test_every_module_imports_only_its_layer_and_below():
    wrong = []
    for layer, allowed in ALLOWED.items():
        files = [ROOT / f"{layer}.py"] if (ROOT / f"{layer}.py").is_file() else sorted((ROOT / layer).rglob("*.py"))
        assert files, layer
        for f in files:
            extra = _imports(f) - allowed - {layer}
            if extra:
                wrong.append(f"{f.relative_to(ROOT)} imports {sorted(extra)}")
    assert not wrong, "\n".join(wrong)


def test_no_relative_imports_in_the_package():
    rel = [f"{f.relative_to(ROOT)}:{n.lineno}" for layer in ALLOWED
           for f in ([ROOT / f"{layer}.py"] if (ROOT / f"{layer}.py").is_file() else (ROOT / layer).rglob("*.py"))
           for n in ast.walk(ast.parse(f.read_text())) if isinstance(n, ast.ImportFrom) and n.level > 0]
    assert not rel, rel


MAX_FUNCTION_LINES = 100


def test_no_function_outside_the_tests_is_longer_than_100_lines():
    """A function past a screenful is several steps that want names of their own."""
    long = []
    files = [f for layer in (*ALLOWED, "bench") for f in
             ([ROOT / f"{layer}.py"] if (ROOT / f"{layer}.py").is_file() else sorted((ROOT / layer).rglob("*.py")))]
    for path in files:
        rel = path.relative_to(ROOT)
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                n = node.end_lineno - node.lineno + 1
                if n > MAX_FUNCTION_LINES:
                    long.append(f"{rel}:{node.lineno} {node.name}: {n} lines")
    assert not long, "\n".join(long)


def _imported_modules(path: Path) -> set[str]:
    """The ``hapbridge.*`` modules a module imports anywhere (inside functions too), as dotted names."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0 and node.module.startswith("hapbridge."):
            out.add(node.module)
            out.update(f"{node.module}.{a.name}" for a in node.names)
        elif isinstance(node, ast.Import):
            out.update(a.name for a in node.names if a.name.startswith("hapbridge."))
    return out


def test_no_two_modules_import_each_other():
    """Within a layer the imports go one way too (a module importing one that imports it back,
    even inside a function, is one concept split in two files)."""
    modules = {}
    for layer in ALLOWED:
        files = [ROOT / f"{layer}.py"] if (ROOT / f"{layer}.py").is_file() else sorted((ROOT / layer).rglob("*.py"))
        for f in files:
            name = "hapbridge." + ".".join(f.relative_to(ROOT).with_suffix("").parts)
            modules[name.removesuffix(".__init__")] = f
    deps = {m: {d for d in _imported_modules(f) if d in modules and d != m} for m, f in modules.items()}
    pairs = sorted({tuple(sorted((a, b))) for a, ds in deps.items() for b in ds if a in deps.get(b, ())})
    assert not pairs, pairs
