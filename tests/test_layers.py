"""Dependencies point one way: core <- adapters <- runtime <- apps and analysis.

The daemon's import graph (the service module, and the command line it starts from) holds
no simulator, no plotting, no progress bars and no Dask: those belong to the apps and the
analysis, and their libraries to extras.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "estimator_svc"
LAYERS = ("core", "adapters", "runtime", "apps", "analysis")
ALLOWED = {
    "core": set(),
    "adapters": {"core"},
    "runtime": {"core", "adapters"},
    "analysis": {"core", "adapters", "runtime"},
    "apps": {"core", "adapters", "runtime", "analysis"},
}
"""The layers each layer may import (besides itself and the shared estimator_svc.errors,
estimator_svc.files and estimator_svc.console)."""
SHARED = ("errors", "files", "console")
RUNTIME_FORBIDDEN = ("sim_ecu", "matplotlib", "tqdm", "dask", "distributed")


def _imports(path: Path) -> list[str]:
    """Absolute names of every module a file imports, at any depth in the file."""
    tree = ast.parse(path.read_text(), filename=str(path))
    package = ".".join(path.relative_to(ROOT).with_suffix("").parts[:-1])
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)] if node.level > 1 else base
                out.append(".".join(base + ([node.module] if node.module else [])))
            elif node.module:
                out.append(node.module)
    return out


@pytest.mark.parametrize("layer", LAYERS)
def test_a_layer_imports_only_the_layers_below_it(layer: str) -> None:
    for path in (PACKAGE / layer).rglob("*.py"):
        for name in _imports(path):
            parts = name.split(".")
            if parts[0] == "sim_ecu":
                assert layer in ("apps", "analysis"), f"{path.relative_to(ROOT)} imports {name}"
            if parts[0] != "estimator_svc" or len(parts) < 2 or parts[1] in SHARED:
                continue
            other = parts[1]
            assert other == layer or other in ALLOWED[layer], (
                f"{path.relative_to(ROOT)} ({layer}) imports {name} ({other})"
            )


def test_the_simulator_uses_no_app_or_analysis_module() -> None:
    for path in (ROOT / "sim_ecu").rglob("*.py"):
        for name in _imports(path):
            parts = name.split(".")
            if parts[0] == "estimator_svc" and len(parts) > 1:
                assert parts[1] not in ("apps", "analysis"), f"{path.name} imports {name}"


@pytest.mark.parametrize("module", ["estimator_svc.runtime.service", "estimator_svc.apps.cli"])
def test_the_daemons_import_graph_holds_no_simulator_plotting_or_dask(module: str) -> None:
    code = (
        f"import sys, {module}; "
        f"print(sorted({{m.split('.')[0] for m in sys.modules}} & {set(RUNTIME_FORBIDDEN)!r}))"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert res.stdout.strip() == "[]", res.stdout


def test_the_demo_offers_the_simulators_noise_models() -> None:
    # The command line names them without importing the simulator: keep the lists equal.
    from estimator_svc.apps.cli import build_parser
    from sim_ecu.scenarios import NoiseModel

    demo = build_parser()._subparsers._group_actions[0].choices["demo"]  # type: ignore[union-attr]
    noise = next(a for a in demo._actions if a.dest == "noise")
    assert set(noise.choices) == {m.value for m in NoiseModel}
