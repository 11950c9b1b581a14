"""A simulated pan-tilt unit: the true chain, its zero offsets, encoder noise and per-move repeatability.

Angles follow FORMATS.md: the chain is ``T_body_pan @ Rz(pan) @ T_pan_tilt @ Ry(tilt) @ T_tilt_cam`` evaluated at
the TRUE angles, and the offsets are what must be added to the reported angles to get the true ones
(``true = reported + offset``). A power-up zero shift is a change of these offsets.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..geometry.pantilt import PanTiltChain


@dataclass(frozen=True)
class PanTiltOptions:
    """encoders : the unit reports its measured angles (else: commanded angles only, as on ROAZ II)
    encoder_noise_rad : standard deviation of a reported angle around the true one (encoders only)
    jitter_rad : per-move repeatability, standard deviation of the reached angle around the commanded one
    zero_offset_rad : (pan, tilt) offsets, true = reported + offset
    """

    encoders: bool = False
    encoder_noise_rad: float = 0.0002
    jitter_rad: float = 0.0003
    zero_offset_rad: tuple[float, float] = (0.0, 0.0)


@dataclass
class PanTiltSim:
    """The unit during one session: moves to commanded angles and reports what the session records."""

    chain: PanTiltChain
    options: PanTiltOptions
    rng: np.random.Generator
    moves: list = field(default_factory=list)

    def move(self, pan_cmd_rad: float, tilt_cmd_rad: float) -> dict:
        """Drive to the commanded angles. Returns the true angles, what the unit reports, and T_body_cam."""
        o = self.options
        jitter = self.rng.normal(scale=o.jitter_rad, size=2) if o.jitter_rad > 0 else np.zeros(2)
        # The motor reaches commanded + jitter in its own (reported) scale; the true angle adds the zero offset.
        reached = np.array([pan_cmd_rad, tilt_cmd_rad]) + jitter
        true = reached + np.asarray(o.zero_offset_rad, float)
        if o.encoders:
            noise = self.rng.normal(scale=o.encoder_noise_rad, size=2) if o.encoder_noise_rad > 0 else 0.0
            reported = reached + noise
        else:
            reported = np.array([pan_cmd_rad, tilt_cmd_rad], float)
        move = {"commanded": (float(pan_cmd_rad), float(tilt_cmd_rad)),
                "true": (float(true[0]), float(true[1])),
                "reported": (float(reported[0]), float(reported[1])),
                "T_body_cam": self.chain.T_body_cam(true[0], true[1])}
        self.moves.append(move)
        return move
