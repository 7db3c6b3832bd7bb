"""Checks the ctypes mirrors against the layout the Rust contract prints.

    cargo run -q -p terrain-msgs --example contract_layout > layout.json
    PYTHONPATH=python python3 -m terrain_ipp.check_contract layout.json

Prints one line per disagreement and exits 1 if there is any, 0 (and "contract ok") if none.
"""

import ctypes
import json
import sys

from . import contract

_SCALARS = {
    ctypes.c_uint8: "u8",
    ctypes.c_uint32: "u32",
    ctypes.c_uint64: "u64",
    ctypes.c_double: "f64",
}


def _type_text(t):
    """The Rust side's name of a field type: ``u64``, ``f64[3]``."""
    if issubclass(t, ctypes.Array):
        return f"{_type_text(t._type_)}[{t._length_}]"
    return _SCALARS.get(t, t.__name__)


def _compare_type(name, rust, problems):
    cls = getattr(contract, name, None)
    if cls is None or cls not in contract.PAYLOADS:
        problems.append(f"{name}: no mirror in terrain_ipp.contract")
        return
    for what, ours, theirs in (
        ("type name", cls.type_name(), rust["type_name"]),
        ("size", ctypes.sizeof(cls), rust["size"]),
        ("alignment", ctypes.alignment(cls), rust["align"]),
    ):
        if ours != theirs:
            problems.append(f"{name}: {what} {ours!r} in Python, {theirs!r} in Rust")
    ours = [n for n, _ in cls._fields_]
    theirs = [f["name"] for f in rust["fields"]]
    if ours != theirs:
        problems.append(f"{name}: fields {ours} in Python, {theirs} in Rust")
        return
    for (field, t), f in zip(cls._fields_, rust["fields"]):
        desc = getattr(cls, field)
        for what, mine, other in (
            ("offset", desc.offset, f["offset"]),
            ("size", desc.size, f["size"]),
            ("type", _type_text(t), f["type"]),
        ):
            if mine != other:
                problems.append(f"{name}.{field}: {what} {mine!r} in Python, {other!r} in Rust")


def check(rust):
    """Every disagreement between the mirrors and ``rust`` (the parsed JSON), as text."""
    problems = []
    if contract.CONTRACT_VERSION != rust["version"]:
        problems.append(
            f"CONTRACT_VERSION {contract.CONTRACT_VERSION} in Python, {rust['version']} in Rust"
        )
    for key, value in rust["constants"].items():
        if getattr(contract, key, None) != value:
            problems.append(f"{key} {getattr(contract, key, None)!r} in Python, {value} in Rust")
    if contract.SLICE_ELEMENT != rust["slice_element"]:
        problems.append(f"SLICE_ELEMENT {contract.SLICE_ELEMENT!r}, {rust['slice_element']!r} in Rust")
    if set(contract.SERVICES) != set(rust["services"]):
        problems.append(f"services {sorted(contract.SERVICES)} in Python, {sorted(rust['services'])} in Rust")
    for leaf, full in rust["services"].items():
        if leaf in contract.SERVICES and contract.service_name(leaf) != full:
            problems.append(f"service {leaf}: {contract.service_name(leaf)!r} in Python, {full!r} in Rust")
    for group, values in rust["codes"].items():
        ours = getattr(contract, group.upper(), None)
        ours = dict(ours.items()) if ours is not None else None
        if ours != values:
            problems.append(f"codes {group}: {ours} in Python, {values} in Rust")
    for name, layout in rust["types"].items():
        _compare_type(name, layout, problems)
    extra = {c.__name__ for c in contract.PAYLOADS} - set(rust["types"])
    for name in sorted(extra):
        problems.append(f"{name}: mirrored in Python, not a payload in Rust")
    return problems


def main(argv):
    if len(argv) != 2:
        print("usage: python3 -m terrain_ipp.check_contract LAYOUT.json", file=sys.stderr)
        return 2
    try:
        with open(argv[1], encoding="utf-8") as f:
            rust = json.load(f)
    except (OSError, ValueError) as e:
        print(f"check_contract: cannot read {argv[1]}: {e}", file=sys.stderr)
        return 2
    problems = check(rust)
    for p in problems:
        print(p)
    if problems:
        return 1
    print(f"contract ok: {len(rust['types'])} payloads, {len(rust['services'])} services")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
