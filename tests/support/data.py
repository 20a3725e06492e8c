"""Where the real test data lives: AVREG_DATA_DIR, else ../shared/data beside the checkout,
else /work/shared/data (this machine's copy, for clones made elsewhere, like CI's)."""

from __future__ import annotations

import os
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def data_dir(name: str) -> Path:
    candidates = []
    if os.environ.get("AVREG_DATA_DIR"):
        candidates.append(Path(os.environ["AVREG_DATA_DIR"]) / name)
    candidates += [REPO.parent / "shared" / "data" / name, Path("/work/shared/data") / name]
    for path in candidates:
        if path.is_dir():
            return path
    return candidates[0]
