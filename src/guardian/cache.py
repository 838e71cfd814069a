"""The artefact cache: costly results (value functions, trained estimators) keyed by config hash.

The cache lives in $GUARDIAN_CACHE_DIR, else the user's cache directory (~/.cache/guardian).
An entry is reused only when the config that made it hashes the same; otherwise it is rebuilt.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import time
from pathlib import Path
from typing import Callable

from guardian.reach.value_function import ValueFunction

ENV_VAR = "GUARDIAN_CACHE_DIR"


def cache_dir(override: str | Path | None = None) -> Path:
    """Returns the cache directory: `override`, else $GUARDIAN_CACHE_DIR, else ~/.cache/guardian."""
    if override is not None:
        return Path(override)
    if os.environ.get(ENV_VAR):
        return Path(os.environ[ENV_VAR])
    base = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache"))
    return base / "guardian"


def config_key(config: dict) -> str:
    """Returns a short stable hash of a JSON-able config."""
    return hashlib.sha256(json.dumps(config, sort_keys=True, default=str).encode()).hexdigest()[:16]


def cached_value_function(
    name: str, config: dict, build: Callable[[], ValueFunction], directory: str | Path | None = None
) -> tuple[ValueFunction, bool]:
    """Returns (V, was_cached): loaded from the cache when `config` matches, else built and stored.

    The stored V keeps the metadata `build` gave it (e.g. the solve report and the invariance
    certificate) plus `build_seconds`; an entry without metadata predates it and is rebuilt.
    """
    path = cache_dir(directory) / "value_functions" / f"{name}-{config_key(config)}.npz"
    if path.exists():
        try:
            value_fn = ValueFunction.load(path, expected_config=config)
            if value_fn.metadata:
                return value_fn, True
        except ValueError:
            pass
        path.unlink()  # corrupt, stale or without metadata: rebuild below
    start = time.perf_counter()
    value_fn = build()
    metadata = {**value_fn.metadata, "build_seconds": time.perf_counter() - start}
    value_fn = ValueFunction(value_fn.grid, value_fn.values, config, metadata)
    value_fn.save(path)
    return value_fn, False


def list_entries(directory: str | Path | None = None) -> list[Path]:
    """Returns every file in the cache."""
    root = cache_dir(directory)
    return sorted(p for p in root.rglob("*") if p.is_file()) if root.exists() else []


def clear(directory: str | Path | None = None) -> int:
    """Removes the cache; returns how many files were removed."""
    entries = list_entries(directory)
    root = cache_dir(directory)
    if root.exists():
        shutil.rmtree(root)
    return len(entries)
