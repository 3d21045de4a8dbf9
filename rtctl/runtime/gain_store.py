"""The daemon's gain store (`<state dir>/gains/`): every installed K.json, versioned.

Files are `NNNN-<name>-<sha12>.json` (the version zero-padded to 4 digits at least, any
width past 9999), written atomically and never changed; `current` is a
symlink to the active one, swapped by atomic rename; `history` lists the versions that
were made current, oldest first, which is what rollback walks back along.
"""

from __future__ import annotations

import json
import os
import re
from dataclasses import dataclass
from pathlib import Path

from rtctl.design import gains
from rtctl.design.gains import GainFile
from rtctl.errors import RtctlError

NAME = re.compile(r"^(\d+)-.*\.json$")


class StoreError(RtctlError):
    """The gain store cannot do what was asked; the message says why."""


@dataclass(frozen=True)
class StoredGain:
    version: int
    path: Path
    gain: GainFile


class GainStore:
    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)

    def _ensure(self) -> None:
        try:
            self.root.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise StoreError(f"gain store {self.root}: cannot create: {exc.strerror}") from None

    def _files(self) -> dict[int, Path]:
        if not self.root.is_dir():
            return {}
        return {int(m.group(1)): p for p in self.root.iterdir() if (m := NAME.match(p.name))}

    def versions(self) -> list[int]:
        return sorted(self._files())

    def path_of(self, version: int) -> Path:
        path = self._files().get(version)
        if path is None:
            raise StoreError(f"gain store {self.root}: no version {version}")
        return path

    def load(self, version: int) -> StoredGain:
        path = self.path_of(version)
        return StoredGain(version, path, gains.load(path))

    def add(self, gain: GainFile) -> int:
        """Store a (verified) gain as the next version; does not make it current."""
        self._ensure()
        version = max(self.versions(), default=0) + 1
        name = re.sub(r"[^A-Za-z0-9_.-]", "_", gain.name or "gain")[:40]
        sha = gains.save(gain, self.root / f".{version:04d}.tmp")
        final = self.root / f"{version:04d}-{name}-{sha[:12]}.json"
        os.replace(self.root / f".{version:04d}.tmp", final)
        return version

    def discard(self, version: int) -> None:
        """Remove a file `add` wrote whose gain never became current (a refused swap)."""
        cur = self.current()
        if version in self.history() or (cur is not None and cur.version == version):
            raise StoreError(f"gain store {self.root}: version {version} has been current; "
                             "it stays")
        self.path_of(version).unlink()

    def current(self) -> StoredGain | None:
        link = self.root / "current"
        if not link.is_symlink():
            return None
        m = NAME.match(os.readlink(link))
        return self.load(int(m.group(1))) if m else None

    def history(self) -> list[int]:
        try:
            return json.loads((self.root / "history").read_text())
        except FileNotFoundError:
            return []

    def activate(self, version: int) -> StoredGain:
        """Make `version` current: the symlink is replaced by an atomic rename."""
        stored = self.load(version)
        tmp = self.root / ".current.tmp"
        tmp.unlink(missing_ok=True)
        os.symlink(stored.path.name, tmp)
        os.replace(tmp, self.root / "current")
        history = [*self.history(), version]
        (self.root / ".history.tmp").write_text(json.dumps(history))
        os.replace(self.root / ".history.tmp", self.root / "history")
        return stored

    def previous(self) -> int:
        """The version that was current before the current one."""
        history = self.history()
        cur = self.current()
        earlier = [v for v in history[:-1] if cur is None or v != cur.version]
        if not earlier:
            raise StoreError(f"gain store {self.root}: nothing to roll back to "
                             f"(history {history})")
        return earlier[-1]

    def rollback(self) -> StoredGain:
        version = self.previous()
        stored = self.activate(version)
        # Drop the rolled-back entry and the re-activation so repeated rollbacks walk back.
        history = self.history()[:-2]
        (self.root / ".history.tmp").write_text(json.dumps(history))
        os.replace(self.root / ".history.tmp", self.root / "history")
        return stored
