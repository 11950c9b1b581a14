"""The simulator: a world, a laser scanner and cameras that see it, capture plans, and the ground truth of each.

Everything is in the robot's body frame (REP 103: x forward, y left, z up), metres, so the truth is known exactly.
Start at :func:`lasercal.sim.session.simulate_session` (what ``lasercal simulate`` runs): it builds the site, scans
it, plans and renders the captures and writes a complete session in the FORMATS.md layout with ``truth.yaml``
beside it. The pieces, from the world up (import the module you need; this package imports nothing):

- :mod:`.scene` -- analytic primitives, materials and targets, and the exact vectorised ray caster;
- :mod:`.layout` -- the calibration site around a robot: ground, walls, the hull with its fiducials, the targets;
- :mod:`.scanner` -- a FARO Focus3D class terrestrial scanner (range noise, return strength, an organised grid);
  :mod:`.scanfiles` writes its scan as E57 and PLY;
- :mod:`.pantilt` -- the true pan-tilt chain, its zero offsets, encoder noise and per-move repeatability;
- :mod:`.render` -- thermal (apparent temperature, PSF, NETD, vignetting) and visible (lit, shaded) images through
  the camera model, with the true image of every target;
- :mod:`.plans` -- capture plans (calibration, fixed, excursion, power-up) and the camera streams' time stamps.
"""
