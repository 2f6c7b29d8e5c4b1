"""Problems found in a tree or cell file: where (file:line:col, tree path) and what.

Every loader in the executive collects *all* problems it can find before giving up, so an
engineer fixes a file in one pass instead of one error per run.
"""
from __future__ import annotations

import difflib
from dataclasses import dataclass, field
from typing import Iterable, NamedTuple


class Src(NamedTuple):
    """A position in a source file (1-based line and column, like editors show). A NamedTuple
    because a 500-node tree creates tens of thousands of them while loading."""

    file: str
    line: int = 0
    col: int = 0

    def __str__(self) -> str:
        if self.line:
            return f"{self.file}:{self.line}:{self.col}"
        return self.file


@dataclass(frozen=True)
class Problem:
    src: Src
    message: str
    path: str = ""          # path in the tree (root/main/pick) or in the config (devices.arm)
    severity: str = "error"  # error | warning

    def __str__(self) -> str:
        where = f" [{self.path}]" if self.path else ""
        return f"{self.src}: {self.severity}: {self.message}{where}"

    def to_dict(self) -> dict:
        return {"file": self.src.file, "line": self.src.line, "col": self.src.col,
                "path": self.path, "severity": self.severity, "message": self.message}


@dataclass
class Problems:
    """An accumulating list of problems."""

    items: list[Problem] = field(default_factory=list)

    def add(self, src: Src, message: str, path: str = "", severity: str = "error") -> None:
        self.items.append(Problem(src, message, path, severity))

    def extend(self, other: Iterable[Problem]) -> None:
        self.items.extend(other)

    @property
    def errors(self) -> list[Problem]:
        return [p for p in self.items if p.severity == "error"]

    def __bool__(self) -> bool:
        return bool(self.errors)

    def __iter__(self):
        return iter(self.items)

    def __len__(self) -> int:
        return len(self.items)

    def sorted(self) -> list[Problem]:
        return sorted(self.items, key=lambda p: (p.src.file, p.src.line, p.src.col, p.message))

    def format(self) -> str:
        return "\n".join(str(p) for p in self.sorted())


class ValidationFailed(Exception):
    """Raised by loaders when a file has errors; carries every problem found."""

    def __init__(self, problems: Problems | list[Problem]):
        items = problems.items if isinstance(problems, Problems) else list(problems)
        self.problems = Problems(list(items))
        n = len(self.problems.errors)
        super().__init__(f"{n} error{'s' if n != 1 else ''}:\n" + self.problems.format())


def closest(name: str, candidates: Iterable[str], n: int = 3) -> str:
    """' (did you mean: a, b?)' or '' -- difflib's ratio, case-insensitive."""
    cands = list(candidates)
    lower = {c.lower(): c for c in cands}
    hits = difflib.get_close_matches(name.lower(), list(lower), n=n, cutoff=0.5)
    if not hits:
        return ""
    return " (did you mean: " + ", ".join(lower[h] for h in hits) + "?)"
