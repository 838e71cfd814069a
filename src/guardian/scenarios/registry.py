"""The scenario registry and config files: below the CLI, sweeps and audits, which all use them.

Each scenario is a module of `guardian.scenarios` with one config dataclass (named *Config) and
the functions `add_arguments(parser)`, `config_from_args(args, base)` and `run(config, out, cache_dir)`.
"""

from __future__ import annotations

import ast
import dataclasses
import importlib
import importlib.util
import json
import re
from pathlib import Path

SCENARIOS = {
    "scalar": "guardian.scenarios.scalar",
    "scalar-cbf": "guardian.scenarios.scalar_cbf",
    "landmarks": "guardian.scenarios.landmarks",
    "taxinet": "guardian.scenarios.taxinet",
}


def scenario_module(name: str):
    """Returns the module of scenario `name`; raises SystemExit with the known names if unknown."""
    if name not in SCENARIOS:
        raise SystemExit(f"unknown scenario {name!r}; choose from {', '.join(SCENARIOS)}")
    return importlib.import_module(SCENARIOS[name])


def scenario_summary(name: str) -> str:
    """Returns the first sentence of scenario `name`'s module docstring, read without importing the module."""
    source = Path(importlib.util.find_spec(SCENARIOS[name]).origin).read_text()
    paragraph = " ".join((ast.get_docstring(ast.parse(source)) or "").split("\n\n")[0].split())
    return re.split(r"(?<!vs)\.\s", paragraph)[0].rstrip(".") + "."


def config_class(module):
    """Returns the scenario's config dataclass: the only dataclass named *Config that the module defines, or
    that its companion module `<module>_config` defines (a scenario of several modules keeps it there)."""
    homes = (module.__name__, f"{module.__name__}_config")
    classes = [v for k, v in vars(module).items()
               if k.endswith("Config") and dataclasses.is_dataclass(v) and v.__module__ in homes]
    if len(classes) != 1:
        raise RuntimeError(f"{module.__name__} must define (or import from {homes[1]}) exactly one *Config dataclass")
    return classes[0]


def load_config(module, path: str | None):
    """Returns the scenario's config, read from a TOML/JSON/YAML file if `path` is given."""
    cls = config_class(module)
    if path is None:
        return cls()
    text = Path(path).read_text()
    if path.endswith(".toml"):
        import tomllib
        data = tomllib.loads(text)
    elif path.endswith((".yaml", ".yml")):
        import yaml
        data = yaml.safe_load(text)
    else:
        data = json.loads(text)
    data = data.get("config", data)
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = set(data) - known
    if unknown:
        raise SystemExit(f"{path}: unknown settings {sorted(unknown)} for {cls.__name__}; "
                         f"known: {sorted(known)}")
    return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in data.items()})  # frozen configs hash
