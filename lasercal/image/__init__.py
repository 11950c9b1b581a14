"""Camera images: reading them, board intrinsics, sub-pixel target detection, stream sync, thermal-visible pairing.

Pixels follow OpenCV (u right, v down, the centre of the top-left pixel is (0, 0)); thermal images stay raw counts
(centikelvin) as read. Modules, by the question they answer (import the module you need; this package imports
nothing, so ``lasercal --help`` stays instant):

- :mod:`.load` -- read an 8/16-bit image as stored (:func:`~.load.read_image`) and derive the 8-bit image board
  finders work on (:func:`~.load.to_detection_u8`: percentile stretch, CLAHE, inversion for thermal boards);
- :mod:`.boards` (the ``--board`` spec, board finding in one image), :mod:`.intrinsics` (Zhang's calibration of
  many views through OpenCV, D-optimal frame selection, diagnostics) and :mod:`.coverage` (its coverage plot):
  what ``lasercal intrinsics`` runs;
- :mod:`.detect` -- the entry point for calibration targets: :func:`~.detect.detect_targets` finds spheres, flat
  disks and two-by-two quadrant targets in one image, each with the image of its TRUE 3D centre and a covariance,
  blind or around predictions; it composes :mod:`.blobs` (round targets: candidates, silhouette edges and models,
  the pixel model of lit spheres) and :mod:`.saddle` (quadrant targets);
- :mod:`.sync` -- pair the frames of two camera streams by time stamp, skipping thermal NUC gaps;
- :mod:`.pairing` -- pair one capture's detections across the thermal and visible cameras by epipolar geometry.
"""
