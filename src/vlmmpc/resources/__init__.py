"""Files shipped inside the package: the paper's reference memory (``memory/paper_table2.yaml``,
TABLE 2), the prompt templates (``prompts/*.j2``) and the example configs (``configs/``, the
checkout's ``configs`` folder). In a checkout, ``configs/memory`` and ``configs/prompts`` link
here. A config names a shipped file ``package:NAME`` (``memory: package:memory/paper_table2.yaml``,
``vlmmpc run --config package:configs/mpc.yaml``); to edit the templates, copy them out
(``vlmmpc prompts --out DIR``) and point ``prompts:`` at the copy."""

from __future__ import annotations

from importlib.resources import files
from pathlib import Path

#: a config path that names a file shipped here (``package:memory/paper_table2.yaml``)
PACKAGE_PREFIX = "package:"


def path(name: str = "") -> Path:
    """The shipped file or folder ``name`` (relative to this package), as a file-system path."""
    root = Path(str(files(__name__)))
    return root / name if name else root


def resolve(p: str | Path) -> Path:
    """``package:NAME`` → :func:`path` (NAME); any other path unchanged."""
    s = str(p)
    return path(s[len(PACKAGE_PREFIX):].lstrip("/")) if s.startswith(PACKAGE_PREFIX) else Path(p)
