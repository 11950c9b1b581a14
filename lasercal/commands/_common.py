"""What several commands print the same way: warnings (repeated ones counted, not listed) and partial results.

Pure standard library (the commands package imports nothing heavy at module level).
"""

from __future__ import annotations

import re
from collections import OrderedDict

_WHERE = re.compile(r"^(?P<where>[^\s:/]+/[^\s:/]+): ")
_NUMBER = re.compile(r"[-+]?\d+(?:\.\d+)?(?:e[-+]?\d+)?", re.IGNORECASE)
SHOWN_PLACES = 6
"""Images named after a repeated warning before "..." ."""


def warning_lines(warnings) -> list[str]:
    """``warning: ...`` lines, a warning repeated over images (the same text up to the ``capture/camera:`` prefix
    and its numbers) printed once with the count and the images it concerns."""
    groups: OrderedDict[str, list] = OrderedDict()
    for w in warnings:
        w = str(w)
        m = _WHERE.match(w)
        where, text = (m.group("where"), w[m.end():]) if m else (None, w)
        key = _NUMBER.sub("#", text)
        groups.setdefault(key, []).append((where, w, text))
    lines = []
    for items in groups.values():
        if len(items) == 1:
            lines.append(f"warning: {items[0][1]}")
            continue
        places = [w for w, _, _ in items if w]
        shown = ", ".join(places[:SHOWN_PLACES]) + (f", ... ({len(places) - SHOWN_PLACES} more)"
                                                    if len(places) > SHOWN_PLACES else "")
        lines.append(f"warning: {len(items)} times: {items[0][2]}" + (f" (in {shown}; the first shown)"
                                                                       if places else ""))
    return lines


def left_out_cameras(robot, calibration, details=None) -> dict[str, str]:
    """{camera: why} of the robot's cameras missing from a calibration (every image of it unusable), why being the
    count of its skipped images and their most frequent reason, cut short."""
    out = {}
    for name in robot.cameras:
        if name in calibration.cameras:
            continue
        reasons = [s.reason for s in (details.diagnostics.skipped if details is not None else ()) if s.camera == name]
        if reasons:
            common = max(set(reasons), key=reasons.count)
            short = common if len(common) <= 100 else common[:100] + "..."
            out[name] = f"{len(reasons)} image(s) unusable, e.g. {short}"
        else:
            out[name] = "no capture could be matched"
    return out
