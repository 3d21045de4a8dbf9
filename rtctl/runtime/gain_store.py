"""The daemon's gain store (`<state dir>/gains/`): every installed K.json, versioned
(`rtctl.runtime.store`: one file per version, `current`, `history`)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from rtctl.design import gains
from rtctl.design.gains import GainFile
from rtctl.runtime.store import StoreError, VersionedStore

__all__ = ["GainStore", "StoreError", "StoredGain"]


@dataclass(frozen=True)
class StoredGain:
    version: int
    path: Path
    gain: GainFile


class GainStore(VersionedStore):
    kind = "gain store"

    def load(self, version: int) -> StoredGain:
        path = self.path_of(version)
        return StoredGain(version, path, gains.load(path))

    def add(self, gain: GainFile) -> int:
        """Store a (verified) gain as the next version; does not make it current."""
        return self.add_file(gain.name or "gain", lambda tmp: gains.save(gain, tmp))

    def current(self) -> StoredGain | None:
        version = self.current_version()
        return None if version is None else self.load(version)

    def activate(self, version: int) -> StoredGain:
        self.activate_version(version)
        return self.load(version)

    def rollback(self) -> StoredGain:
        return self.load(self.rollback_version())
