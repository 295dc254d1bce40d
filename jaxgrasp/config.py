"""Config files: ``configs/<name>.py`` with ``get_config(variant)``.

A config is selected on the command line as ``configs/<name>.py[:variant]`` and
fields are overridden with ``key.sub=value`` pairs (values parsed as Python
literals, else kept as strings; the field's type is enforced by
``ml_collections.ConfigDict``). The resolved config is saved next to a run's
outputs so the run can be repeated.
"""

from __future__ import annotations

import ast
import importlib.util
import json
import pathlib
from typing import Sequence

import ml_collections


def load_config(spec: str) -> ml_collections.ConfigDict:
    """Load ``path/to/config.py[:variant]`` and return ``get_config(variant)``.

    ``get_config`` takes the variant string (``''`` when none is given).
    """
    path, _, variant = str(spec).partition(":")
    file = pathlib.Path(path)
    if not file.is_file():
        raise FileNotFoundError(f"load_config: no config file at {file} (from {spec!r})")
    mod_spec = importlib.util.spec_from_file_location(f"jaxgrasp_config_{file.stem}", file)
    module = importlib.util.module_from_spec(mod_spec)
    mod_spec.loader.exec_module(module)
    if not hasattr(module, "get_config"):
        raise ValueError(f"load_config: {file} defines no get_config(variant)")
    cfg = module.get_config(variant)
    if not isinstance(cfg, ml_collections.ConfigDict):
        raise TypeError(f"load_config: {file}:get_config returned {type(cfg).__name__}, expected a ConfigDict")
    return cfg


def _parse_value(text: str):
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return text


def apply_overrides(cfg: ml_collections.ConfigDict, overrides: Sequence[str]) -> ml_collections.ConfigDict:
    """Apply ``key.sub=value`` overrides in place; unknown keys raise."""
    for item in overrides:
        key, sep, text = item.partition("=")
        if not sep or not key:
            raise ValueError(f"override {item!r}: expected key=value")
        *parents, leaf = key.split(".")
        node = cfg
        for p in parents:
            if p not in node:
                raise KeyError(f"override {item!r}: config has no field {p!r}")
            node = node[p]
        if leaf not in node:
            raise KeyError(f"override {item!r}: config has no field {key!r} (fields: {sorted(node.keys())})")
        value = _parse_value(text)
        old = node[leaf]
        if isinstance(old, tuple) and isinstance(value, list):
            value = tuple(value)
        if isinstance(old, float) and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        try:
            node[leaf] = value
        except TypeError as e:
            raise TypeError(f"override {item!r}: {e}") from e
    return cfg


def save_config(cfg: ml_collections.ConfigDict, workdir: str | pathlib.Path) -> pathlib.Path:
    """Write the resolved config to ``<workdir>/config.json``."""
    path = pathlib.Path(workdir) / "config.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(cfg.to_dict(), indent=2, sort_keys=True, default=list) + "\n")
    return path
