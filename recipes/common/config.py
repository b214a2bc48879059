"""Resolve a recipe's configuration and print it as shell assignments for ``stages.sh``.

    python recipes/common/config.py conf/default.yaml [conf/tiny.yaml] [--set KEY=VALUE ...]

The first file is the recipe's full default configuration; a second file (``--conf``) overrides
some of its keys and ``--set`` (the ``--key value`` options of ``run.sh``) overrides those. Every
override must name a key of the defaults (a typo fails instead of being ignored) and is parsed as
YAML, so ``--sigma 0.2`` is a number and ``--contrast false`` a boolean. Nested mappings are
flattened with ``_`` (``dbn: {states: 8}`` is ``dbn_states``). Output, one line each:

* ``KEY=VALUE`` (shell-quoted; booleans as ``true``/``false``, lists joined by spaces, ``null``
  as the empty string);
* ``stage_hash=(H0 H1 ... H11)``: for stage ``k`` a digest of the keys that stage ``k`` and the
  stages before it read (by the key's prefix, :data:`STAGE_OF_PREFIX`), so a done-marker whose
  digest differs is stale — changing ``render_size`` reruns the render stage only.

>>> flatten({"dbn": {"states": 8, "iterations": 3}, "sigma": 0.1})
{'dbn_states': 8, 'dbn_iterations': 3, 'sigma': 0.1}
>>> shell_value(True), shell_value([1, 2]), shell_value(None), shell_value("a b")
('true', "'1 2'", "''", "'a b'")
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import re
import shlex
import sys
from pathlib import Path

import yaml

#: Which stage first reads the keys with this prefix (the text before the first ``_``); keys with
#: another prefix count for every stage.
STAGE_OF_PREFIX = {
    "corpus": 0, "gesture": 1, "gestures": 1, "region": 1, "reduce": 1, "segment": 2, "prefilter": 2,
    "retrieval": 3, "threshold": 3, "evaluate": 5, "dbn": 6, "synth": 7, "render": 8, "analyze": 9,
    "gru": 10, "encoder": 11,
}
#: Keys read before the stage their prefix names: what the retriever reads of the region also
#: changes the reduction (stage 1) and the prefilter (stage 2).
STAGE_OF_KEY = {"retrieval_velocity": 1, "retrieval_features": 1}
N_STAGES = 12
_KEY = re.compile(r"^[A-Za-z][A-Za-z0-9_]*$")


def flatten(tree: dict, prefix: str = "") -> dict:
    """``{"a": {"b": 1}}`` → ``{"a_b": 1}``; keys must be shell identifiers."""
    out = {}
    for key, value in tree.items():
        name = f"{prefix}{key}"
        if not _KEY.match(str(name)):
            raise ValueError(f"configuration key {name!r} is not a shell identifier (letters, digits, _)")
        if isinstance(value, dict):
            out.update(flatten(value, f"{name}_"))
        else:
            out[name] = value
    return out


def load(path: Path) -> dict:
    try:
        tree = yaml.safe_load(path.read_text(encoding="utf-8"))
    except OSError as err:
        raise SystemExit(f"config: cannot read {path}: {err.strerror}") from None
    except yaml.YAMLError as err:
        raise SystemExit(f"config: {path}: not valid YAML: {err}") from None
    if tree is None:
        return {}
    if not isinstance(tree, dict):
        raise SystemExit(f"config: {path}: expected a mapping of keys to values at the top level")
    try:
        return flatten(tree)
    except ValueError as err:
        raise SystemExit(f"config: {path}: {err}") from None


def shell_value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if value is None:
        return "''"
    if isinstance(value, (list, tuple)):
        return shlex.quote(" ".join("true" if v is True else "false" if v is False else str(v) for v in value))
    return shlex.quote(str(value))


def stage_of(key: str) -> int:
    return STAGE_OF_KEY.get(key, STAGE_OF_PREFIX.get(key.split("_", 1)[0], 0))


def stage_hashes(config: dict) -> list[str]:
    """Digest of the keys read by stages ``0..k``, for every ``k``."""
    out = []
    for k in range(N_STAGES):
        part = {key: value for key, value in sorted(config.items()) if stage_of(key) <= k}
        out.append(hashlib.sha1(json.dumps(part, sort_keys=True, default=str).encode()).hexdigest()[:12])
    return out


def _parse(text: str):
    try:
        return yaml.safe_load(text) if text else None
    except yaml.YAMLError:
        return text


def resolve(defaults: Path, conf: Path | None, overrides: list[str], base: list[str] = ()) -> dict:
    config = {}
    for item in base:  # run.sh's settings (gesture, region), below the defaults file
        key, _, text = item.partition("=")
        config[key] = _parse(text)
    config.update(load(defaults))
    if conf is not None and conf.resolve() != defaults.resolve():
        for key, value in load(conf).items():
            if key not in config:
                raise SystemExit(f"config: {conf}: unknown key {key!r} (keys of {defaults.name}: {', '.join(config)})")
            config[key] = value
    for item in overrides:
        key, sep, text = item.partition("=")
        key = key.replace("-", "_")
        if not sep:
            raise SystemExit(f"config: expected KEY=VALUE, got {item!r}")
        if key not in config:
            raise SystemExit(f"config: unknown option --{key.replace('_', '-')} (configuration keys: "
                             f"{', '.join(k.replace('_', '-') for k in config)})")
        config[key] = _parse(text)
    for key in config:
        if key.split("_", 1)[0] not in STAGE_OF_PREFIX:
            raise SystemExit(f"config: key {key!r} has no known prefix ({', '.join(STAGE_OF_PREFIX)}): the prefix "
                             "says which stage reads it, so that changing it reruns that stage")
    return config


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("defaults", type=Path)
    parser.add_argument("conf", type=Path, nargs="?")
    parser.add_argument("--base", action="append", default=[], metavar="KEY=VALUE",
                        help="a value below the defaults file (run.sh's gesture and region)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="an override")
    parser.add_argument("--write-yaml", type=Path, metavar="FILE", help="also write the resolved configuration here")
    args = parser.parse_args(argv)
    config = resolve(args.defaults, args.conf, args.set, args.base)
    if args.write_yaml:
        args.write_yaml.parent.mkdir(parents=True, exist_ok=True)
        tmp = args.write_yaml.with_name(f".{args.write_yaml.name}.tmp")
        tmp.write_text(yaml.safe_dump(config, sort_keys=False, default_flow_style=None), encoding="utf-8")
        os.replace(tmp, args.write_yaml)
    for key, value in config.items():
        print(f"{key}={shell_value(value)}")
    print(f"stage_hash=({' '.join(stage_hashes(config))})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
