"""The core package imports no I/O, clock or logging module."""

import ast
import pathlib
import subprocess
import sys

import estimator_svc.core

FORBIDDEN = {
    "can",
    "cantools",
    "zenoh",
    "mcap",
    "time",
    "logging",
    "socket",
    "os",
    "threading",
    "asyncio",
}


def test_core_source_imports_nothing_forbidden() -> None:
    root = pathlib.Path(estimator_svc.core.__file__).parent
    for path in root.rglob("*.py"):
        tree = ast.parse(path.read_text(), filename=str(path))
        for node in ast.walk(tree):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            for name in names:
                assert name.split(".")[0] not in FORBIDDEN, f"{path.name} imports {name}"


def test_importing_the_core_loads_no_io_module() -> None:
    # scipy.linalg (design time) loads logging itself; the bus, codec and log libraries
    # must not be reachable from the core at all.
    code = (
        "import sys; import estimator_svc.core.estimator, estimator_svc.core.recovery;"
        "bad = [m for m in ('can', 'cantools', 'zenoh', 'mcap') if m in sys.modules];"
        "print(','.join(bad))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""
