"""What every benchmark ends with: the targets met or missed, and the JSON file."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any


def finish(out: Any, path: Path, targets: dict[str, bool] | None = None) -> int:
    """Print each target as met/MISS, write ``out`` as JSON to ``path``; exit status 0."""
    if targets is not None:
        out["targets"] = targets
        for name, ok in targets.items():
            print(f"  {'met ' if ok else 'MISS'} {name}")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(out, indent=2) + "\n")
    print(f"wrote {path}")
    return 0
