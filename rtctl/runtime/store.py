"""A directory of versioned files, one per version, never changed once written: the gain
store (`<state dir>/gains/`) and the commissioning records (`<state dir>/commissioning/`).

Files are `NNNN-<name>-<sha12>.json` (the version zero-padded to 4 digits at least, any
width past 9999), written atomically; `current` is a symlink to the active one, swapped by
atomic rename; `history` lists the versions that were made current, oldest first, which is
what rollback walks back along.
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Callable
from pathlib import Path

from rtctl.errors import RtctlError

NAME = re.compile(r"^(\d+)-.*\.json$")


class StoreError(RtctlError):
    """A store cannot do what was asked; the message says why."""


class VersionedStore:
    """The files and links of a store; what a file holds is the subclass's."""

    kind = "store"  # what the store holds, for its messages: "gain store"

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)

    def error(self, text: str) -> StoreError:
        return StoreError(f"{self.kind} {self.root}: {text}")

    def _ensure(self) -> None:
        try:
            self.root.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise self.error(f"cannot create: {exc.strerror}") from None

    def _files(self) -> dict[int, Path]:
        if not self.root.is_dir():
            return {}
        return {int(m.group(1)): p for p in self.root.iterdir() if (m := NAME.match(p.name))}

    def versions(self) -> list[int]:
        return sorted(self._files())

    def path_of(self, version: int) -> Path:
        path = self._files().get(version)
        if path is None:
            raise self.error(f"no version {version}")
        return path

    def add_file(self, name: str, write: Callable[[Path], str]) -> int:
        """Write the next version with `write(tmp) -> sha256 hex`; does not make it current."""
        self._ensure()
        version = max(self.versions(), default=0) + 1
        name = re.sub(r"[^A-Za-z0-9_.-]", "_", name or "file")[:40]
        tmp = self.root / f".{version:04d}.tmp"
        try:
            sha = write(tmp)
            os.replace(tmp, self.root / f"{version:04d}-{name}-{sha[:12]}.json")
        except OSError as exc:
            tmp.unlink(missing_ok=True)
            raise self.error(f"cannot write version {version}: {exc.strerror}") from None
        return version

    def current_version(self) -> int | None:
        link = self.root / "current"
        if not link.is_symlink():
            return None
        m = NAME.match(os.readlink(link))
        return int(m.group(1)) if m else None

    def history(self) -> list[int]:
        try:
            return json.loads((self.root / "history").read_text())
        except FileNotFoundError:
            return []

    def _write_history(self, history: list[int]) -> None:
        (self.root / ".history.tmp").write_text(json.dumps(history))
        os.replace(self.root / ".history.tmp", self.root / "history")

    def activate_version(self, version: int) -> None:
        """Make `version` current: the symlink is replaced by an atomic rename."""
        path = self.path_of(version)
        tmp = self.root / ".current.tmp"
        tmp.unlink(missing_ok=True)
        os.symlink(path.name, tmp)
        os.replace(tmp, self.root / "current")
        self._write_history([*self.history(), version])

    def discard(self, version: int) -> None:
        """Remove a file `add_file` wrote that never became current (a refused swap)."""
        if version in self.history() or self.current_version() == version:
            raise self.error(f"version {version} has been current; it stays")
        self.path_of(version).unlink()

    def previous(self) -> int:
        """The version that was current before the current one."""
        history = self.history()
        cur = self.current_version()
        earlier = [v for v in history[:-1] if v != cur]
        if not earlier:
            raise self.error(f"nothing to roll back to (history {history})")
        return earlier[-1]

    def rollback_version(self) -> int:
        version = self.previous()
        self.activate_version(version)
        # Drop the rolled-back entry and the re-activation so repeated rollbacks walk back.
        self._write_history(self.history()[:-2])
        return version
