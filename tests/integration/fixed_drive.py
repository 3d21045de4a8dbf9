"""A simulated drive of another make: its PDO maps fixed (the EDS says read-only, as many
drives ship) in an order other than the project's, described by an EDS of its own beside
the config, which the simulator plays (`[sim] drive_eds`) and the master reads (`[drive]
eds`)."""

from __future__ import annotations

import re
from pathlib import Path

from rtctl_drivers.device import EDS_DIR

from ..conftest import ROOT

PRODUCT_CODE = 0x00010402


def _subs(text: str, index: str, entries: list[int]) -> str:
    """The mapping parameter `index` (1600 or 1A00) read-only, holding `entries`."""
    head = re.search(rf"\[{index}\]\n(?:.*\n)*?\n", text)
    text = text.replace(head[0], re.sub(r"SubNumber=\d+", f"SubNumber={len(entries) + 1}",
                                        head[0]))
    text = re.sub(rf"\[{index}sub[1-9]\]\n(?:.*\n)*?\n", "", text)  # the old entries
    sub0 = re.search(rf"\[{index}sub0\]\n(?:.*\n)*?\n", text)[0]
    new0 = re.sub(r"DefaultValue=\d+", f"DefaultValue={len(entries)}",
                  sub0.replace("AccessType=rw", "AccessType=ro"))
    mapped = "".join(f"[{index}sub{i}]\nParameterName=Mapped object {i}\nObjectType=0x7\n"
                     f"DataType=0x0007\nAccessType=ro\nDefaultValue=0x{e:08X}\nPDOMapping=0\n\n"
                     for i, e in enumerate(entries, start=1))
    return text.replace(sub0, new0 + mapped)


def fixed_drive_config(where: Path, tpdo: list[int], rpdo: list[int]) -> Path:
    """configs/sim.toml with `[drive]` an EDS whose TPDO1/RPDO1 are fixed to these maps."""
    text = (EDS_DIR / "cia402_drive.eds").read_text()
    text = _subs(_subs(text, "1A00", tpdo), "1600", rpdo)
    text = text.replace("DefaultValue=0x00000402\n", f"DefaultValue=0x{PRODUCT_CODE:08X}\n", 1)
    eds = where / "fixed-pdo-drive.eds"
    eds.write_text(text.replace("FileName=cia402_drive.eds", "FileName=fixed-pdo-drive.eds"))
    config = where / "fixed-pdo.toml"
    # The simulator plays that drive ([sim] drive_eds); the master reads the same EDS.
    config.write_text((ROOT / "configs/sim.toml").read_text().replace(
        'zenoh_config = "zenoh-loopback.json5"',
        f'zenoh_config = "{ROOT / "configs/zenoh-loopback.json5"}"').replace(
        "[sim]\n", f'[sim]\ndrive_eds = "{eds.name}"\n', 1)
        + f'\n[drive]\neds = "{eds.name}"\nproduct_code = 0x{PRODUCT_CODE:08X}\n')
    return config
