"""Small helpers shared by the tests that simulate sessions."""

from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]


def thermal_robot(folder: Path) -> Path:
    """robots/roaz2.yaml without its fixed visible camera (same pan-tilt, same tolerance), written into ``folder``
    with its camera_info file: sessions of this robot render in seconds (no full-resolution visible camera)."""
    folder.mkdir(parents=True, exist_ok=True)
    data = yaml.safe_load((ROOT / "robots" / "roaz2.yaml").read_text())
    del data["cameras"]["visible"]
    (folder / "roaz2_thermal.yaml").write_text((ROOT / "robots" / "roaz2_thermal.yaml").read_text())
    (folder / "roaz2t.yaml").write_text(yaml.safe_dump(data, sort_keys=False))
    return folder / "roaz2t.yaml"
