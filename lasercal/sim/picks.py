"""A picks-only session from a simulated one: what a person would click, drawn from the simulator's truth.

:func:`picked_session` copies a simulated session (``simulate_session``'s folder: session.yaml, scan, images,
truth.yaml) into a new folder whose scan targets are a CloudCompare point list (``picks/scan_picks.txt``, every
target's true centre in the scan frame plus Gaussian picking noise, fiducials included, labelled with the truth's
ids) and whose captures have image picks (``picks/<capture>_<camera>.csv``: the true image of every target centre
that is in view and not hidden, plus Gaussian noise). ``blank_images`` replaces the images of the picked captures by
featureless ones (a constant level with sensor noise), so nothing in them is detectable: the calibration must come
from the picks alone, as with natural corners or targets the detector does not model.
"""

from __future__ import annotations

import os
import shutil
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import yaml

from ..errors import InputError
from ..model.picks import ImagePick, write_image_picks, write_scan_picks
from ..model.yamlio import write_yaml_atomic

SCAN_PICK_SIGMA_M = 0.003
"""A point picked by hand in a scan at 5-10 m: about the point spacing (the ROAZ II procedure's CloudCompare picks)."""
IMAGE_PICK_SIGMA_PX = 0.7
"""A careful click on a zoomed image: between half a pixel and a pixel."""


@dataclass(frozen=True)
class PickNoise:
    """scan_sigma_m : per-axis standard deviation of a scan pick; image_sigma_px : per-axis standard deviation of an
    image pick (also written as the session's ``pick_sigma_px``); seed : the noise's random seed."""

    scan_sigma_m: float = SCAN_PICK_SIGMA_M
    image_sigma_px: float = IMAGE_PICK_SIGMA_PX
    seed: int = 0


def _blank(path: Path, out: Path, rng) -> None:
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputError("unreadable image", path=str(path), fix="re-render the simulated session")
    level = float(np.median(img))
    noise = 2.0 if img.dtype == np.uint8 else 5.0    # grey levels / centikelvin: the simulator's sensor noise
    flat = np.clip(rng.normal(level, noise, img.shape), 0, np.iinfo(img.dtype).max).astype(img.dtype)
    out.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(out), flat):
        raise OSError(f"could not write {out}")


def picked_session(sim_dir, out_dir, noise: PickNoise = PickNoise(), picked_captures=None,
                   blank_images: bool = True) -> Path:
    """Write a picks session from the simulated session ``sim_dir`` into the new folder ``out_dir``.

    picked_captures : capture ids that get image picks (None: all); the others keep their images and are detected
    blank_images : the picked captures' images become featureless (see the module docstring)
    Returns ``out_dir``. The truth (truth.yaml) is copied beside, as the simulator writes it.
    """
    sim_dir, out_dir = Path(sim_dir).resolve(), Path(out_dir)
    if out_dir.exists() and any(out_dir.iterdir()):
        raise InputError("folder exists and is not empty", path=str(out_dir), fix="choose a new folder")
    out_dir.mkdir(parents=True, exist_ok=True)
    out_dir = out_dir.resolve()
    rng = np.random.default_rng(noise.seed)
    session = yaml.safe_load((sim_dir / "session.yaml").read_text())
    truth = yaml.safe_load((sim_dir / "truth.yaml").read_text())
    shutil.copy2(sim_dir / "truth.yaml", out_dir / "truth.yaml")

    scan_rel = session["scan"]["file"]
    (out_dir / scan_rel).parent.mkdir(parents=True, exist_ok=True)
    shutil.copy2(sim_dir / scan_rel, out_dir / scan_rel)
    scan_picks = [(t["id"], np.asarray(t["center_scan"], float) + rng.normal(0.0, noise.scan_sigma_m, 3))
                  for t in truth["targets"]]
    write_scan_picks(out_dir / "picks" / "scan_picks.txt", scan_picks)

    robot = (sim_dir / session["robot"]).resolve()
    session["robot"] = os.path.relpath(robot, out_dir)
    session["scan"]["targets"] = {"kind": "picked", "file": "picks/scan_picks.txt"}
    session["pick_sigma_px"] = float(noise.image_sigma_px)
    for cap in session["captures"]:
        cid = cap["id"]
        picked = picked_captures is None or cid in picked_captures
        for rel in cap["images"].values():
            src, dst = sim_dir / rel, out_dir / rel
            if picked and blank_images:
                _blank(src, dst, rng)
            else:
                dst.parent.mkdir(parents=True, exist_ok=True)
                shutil.copy2(src, dst)
        if not picked:
            continue
        cap["picks"] = {}
        for cam in cap["images"]:
            seen = truth["captures"][cid]["cameras"][cam]["targets_px"]
            picks = [ImagePick(tid, tuple(float(x) for x in np.asarray(uv, float)
                                          + rng.normal(0.0, noise.image_sigma_px, 2)))
                     for tid, uv in seen.items()]
            rel = f"picks/{cid}_{cam}.csv"
            write_image_picks(out_dir / rel, picks)
            cap["picks"][cam] = rel
    write_yaml_atomic(out_dir / "session.yaml", session,
                      header_lines=[f"lasercal picks session from {sim_dir.name}: scan picks sigma "
                                    f"{noise.scan_sigma_m * 1e3:g} mm, image picks sigma {noise.image_sigma_px:g} "
                                    f"px, seed {noise.seed}"])
    return out_dir
