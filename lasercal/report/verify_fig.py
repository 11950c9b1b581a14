"""Figures of `lasercal verify`: each image with the scan's edges laid on it, at the calibration and corrected,
and the report section that shows the latest verify of an output folder.

``overlay_png(image_check)`` draws one image (thermal counts or visible grey stretched to 8 bits, shown at an
integer zoom so a pixel stays a pixel): the scan's edge points at the calibrated pose in red, after the estimated
correction in green, with a caption line of the numbers. ``overlay_pngs(result)`` names them for a history version
(``overlay_<capture>_<camera>.png``); ``verify_section(out_dir)`` is the report's HTML for the newest 'verify'
version kept in ``OUT/history``.
"""

from __future__ import annotations

import html
import json

import cv2
import numpy as np

TARGET_WIDTH_PX = 960
"""Overlays are zoomed by an integer factor to about this width (a 320 px thermal image three times)."""
RED = (40, 40, 230)
GREEN = (60, 200, 60)


def _stretch(img: np.ndarray) -> np.ndarray:
    from ..image.load import to_detection_u8

    return to_detection_u8(img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_BGR2GRAY))


def overlay_png(image_check) -> bytes:
    """PNG bytes of one image with its scan edges (red: the calibration, green: corrected)."""
    from ..image.load import read_image

    img = _stretch(read_image(image_check.image))
    H, W = img.shape
    zoom = max(1, int(round(TARGET_WIDTH_PX / W)))
    big = cv2.resize(cv2.cvtColor(img, cv2.COLOR_GRAY2BGR), (W * zoom, H * zoom), interpolation=cv2.INTER_NEAREST)
    al = image_check.alignment
    for uv, colour in ((al.inlier_uv, RED), (al.inlier_uv_corrected, GREEN)):
        for u, v in np.asarray(uv).reshape(-1, 2):
            if np.isfinite(u) and np.isfinite(v):
                cv2.circle(big, (int((u + 0.5) * zoom), int((v + 0.5) * zoom)), max(1, zoom // 2), colour, -1,
                           lineType=cv2.LINE_AA)
    if al.ok:
        text = (f"{image_check.capture}/{image_check.camera}: edge RMS {al.edge_rms_px:.2f} px -> "
                f"{al.edge_rms_corrected_px:.2f} px, correction " + " ".join(f"{x * 1e3:+.2f}" for x in
                                                                              image_check.correction)
                + f" mrad ({image_check.status})")
    else:
        text = f"{image_check.capture}/{image_check.camera}: {image_check.reason}"
    bar = np.full((28, big.shape[1], 3), 255, np.uint8)
    cv2.putText(bar, text[:160], (6, 19), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (20, 20, 20), 1, cv2.LINE_AA)
    ok, png = cv2.imencode(".png", np.vstack([big, bar]))
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return png.tobytes()


def overlay_name(capture: str, camera: str) -> str:
    return f"overlay_{capture}_{camera}.png"


def overlay_pngs(result) -> dict[str, bytes]:
    """{file name: PNG bytes} of every image of a VerifyResult."""
    return {overlay_name(im.capture, im.camera): overlay_png(im) for im in result.images}


def verify_section(out_dir) -> str:
    """HTML of the report's verify section: the newest 'verify' version of ``out_dir``, or a note that none is
    kept (run lasercal verify SESSION --calibration OUT/calibration.yaml)."""
    import base64

    from ..model.history import latest

    v = latest(out_dir, "verify")
    if v is None or not (v.path / "verify.json").is_file():
        return ('<p class="na">not available: no verify kept for this calibration (run <code>lasercal verify '
                'SESSION --calibration OUT/calibration.yaml</code>)</p>')
    data = json.loads((v.path / "verify.json").read_text())
    rows = []
    for cam, c in data.get("cameras", {}).items():
        corr = c.get("correction") or {}
        sig = c.get("sigma") or {}
        cells = " ".join(f"{corr.get(k, float('nan')) * 1e3:+.3f} ± {sig.get(k, float('nan')) * 1e3:.3f}"
                         for k in ("roll_rad", "pitch_rad", "yaw_rad")) if corr else "-"
        rows.append(f"<tr><td>{html.escape(cam)}</td><td>{html.escape(c.get('status', ''))}</td>"
                    f"<td class='mono'>{html.escape(cells)}</td><td>{c.get('n_images', 0)}</td></tr>")
    figs = []
    for png in sorted(v.path.glob("overlay_*.png")):
        b64 = base64.b64encode(png.read_bytes()).decode()
        figs.append(f'<figure class="shot"><img class="fig" alt="{html.escape(png.stem)}" '
                    f'src="data:image/png;base64,{b64}"><figcaption>{html.escape(png.stem)}: red, the scan\'s '
                    f'edges at the calibration; green, after the correction</figcaption></figure>')
    head = (f"<p>Verify version {v.number} ({html.escape(str(v.meta.get('time', '')))}): "
            f"<b>{html.escape(data.get('status', ''))}</b>, tolerance {data.get('tolerance_rad', 0) * 1e3:g} mrad; "
            f"scan edges {data.get('scan_edges', {}).get('depth', 0):,} depth, "
            f"{data.get('scan_edges', {}).get('intensity', 0):,} intensity.</p>")
    table = ("<table><tr><th>camera</th><th>status</th><th>correction roll pitch yaw (mrad, body axes)</th>"
             "<th>images</th></tr>" + "".join(rows) + "</table>")
    return head + table + "".join(figs)
