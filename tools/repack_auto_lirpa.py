#!/usr/bin/env python3
"""Rewrite the requirements of the auto-lirpa 0.3 wheel so that pip has nothing to complain about.

    python3 tools/repack_auto_lirpa.py auto_LiRPA-0.3-py3-none-any.whl OUT_DIR

auto-lirpa 0.3 (PyPI, 2022) declares ``torch<1.13`` and ``torchvision<0.14`` plus its
developers' tools (pytest, pylint, pytest-order, ninja).  This project runs it on torch
2.13 through the compatibility layer in corwa_crown/verify/lirpa_adapter.py, so it is
installed without its dependencies; pip then reports the unmet pins on every later
install ("pip's dependency resolver does not currently take into account ...").

This script copies the wheel unchanged except for its metadata: the version becomes
``0.3+corwa1`` (a local version label: it still satisfies ``auto-lirpa==0.3``, and
``pip show`` says it is not the upstream file), and ``Requires-Dist`` keeps what the
library imports (torch without the pin, numpy, packaging, appdirs, pyyaml) and drops
torchvision and the development tools, which it does not import.  Every file of the
library keeps its bytes; RECORD is rewritten for the renamed dist-info folder.
tools/install.sh runs it at install time on the wheel downloaded from PyPI.
"""
from __future__ import annotations

import base64
import hashlib
import re
import sys
import zipfile
from pathlib import Path

NAME, VERSION, LOCAL = "auto_LiRPA", "0.3", "0.3+corwa1"
KEEP = {"torch": "torch", "numpy": "numpy (>=1.16)", "packaging": "packaging (>=20.0)",
        "appdirs": "appdirs (>=1.4)", "pyyaml": "pyyaml (>=5.0)"}
DROP = {"torchvision", "pytest", "pylint", "pytest-order", "ninja"}


def _req_name(line: str) -> str:
    return re.split(r"[\s(<>=!~;\[]", line.split(":", 1)[1].strip(), maxsplit=1)[0].lower()


def new_metadata(text: str) -> str:
    """METADATA with the local version and the reduced Requires-Dist list.

    Refuses a requirement it does not know (another wheel than the one this was written for)."""
    head, sep, body = text.partition("\n\n")
    out, seen = [], set()
    for line in head.splitlines():
        if line.startswith("Version:"):
            if line.split(":", 1)[1].strip() != VERSION:
                raise SystemExit(f"repack_auto_lirpa: expected version {VERSION}, the wheel says {line!r}")
            out.append(f"Version: {LOCAL}")
        elif line.startswith("Requires-Dist:"):
            name = _req_name(line)
            if name in KEEP:
                out.append(f"Requires-Dist: {KEEP[name]}")
                seen.add(name)
            elif name not in DROP:
                raise SystemExit(f"repack_auto_lirpa: unknown requirement {line!r}; update KEEP/DROP")
        else:
            out.append(line)
    missing = set(KEEP) - seen
    if missing:
        raise SystemExit(f"repack_auto_lirpa: the wheel does not require {sorted(missing)}; is it auto-lirpa 0.3?")
    return "\n".join(out) + sep + body


def _record_hash(data: bytes) -> str:
    return "sha256=" + base64.urlsafe_b64encode(hashlib.sha256(data).digest()).rstrip(b"=").decode()


def repack(wheel: Path, out_dir: Path) -> Path:
    old_info, new_info = f"{NAME}-{VERSION}.dist-info/", f"{NAME}-{LOCAL}.dist-info/"
    out_dir.mkdir(parents=True, exist_ok=True)
    target = out_dir / wheel.name.replace(f"{NAME}-{VERSION}-", f"{NAME}-{LOCAL}-")
    if target == wheel or f"{NAME}-{VERSION}-" not in wheel.name:
        raise SystemExit(f"repack_auto_lirpa: {wheel.name} is not an {NAME} {VERSION} wheel")
    records = []
    with zipfile.ZipFile(wheel) as src, zipfile.ZipFile(target, "w", zipfile.ZIP_DEFLATED) as dst:
        for info in src.infolist():
            name = info.filename
            if name == old_info + "RECORD":
                continue
            data = src.read(name)
            if name.startswith(old_info):
                name = new_info + name[len(old_info):]
                if name.endswith("/METADATA"):
                    data = new_metadata(data.decode("utf-8")).encode("utf-8")
            dst.writestr(name, data)
            records.append(f"{name},{_record_hash(data)},{len(data)}")
        records.append(f"{new_info}RECORD,,")
        dst.writestr(new_info + "RECORD", "\n".join(records) + "\n")
    return target


def main(argv=None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 2:
        print(__doc__.strip().splitlines()[2].strip(), file=sys.stderr)
        return 2
    print(repack(Path(args[0]), Path(args[1])))
    return 0


if __name__ == "__main__":
    sys.exit(main())
