"""Hierarchical tracker with the non-singular output z = (x3, y3), a point ahead of the axle.

z = (x_m + d cos theta, y_m + d sin theta) with d the look-ahead (default: the nominal
body centre of mass, the paper's (x3, y3), constraints (3)–(4)). With v = r phi1' + b theta'::

    B(theta) = [[r cos, b cos - d sin],      det B = r d  (never singular for d > 0)
                [r sin, b sin + d cos]]

Tracking a point ahead of the axle leaves the heading's zero dynamics
d(theta - theta_r)/dt = -(v/d) sin(theta - theta_r) + ..., stable for forward motion at any
heading, so the heading converges with the time constant d / v (0.8 s at 0.3 m/s).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import ClassVar

from controller.laws.hierarchical import OUTER_OPTIONS, HierarchicalController, Matrix2
from controller.laws.smc import SMC_OPTIONS


class HierarchicalX3Y3(HierarchicalController):
    """:class:`HierarchicalController` on the output (x3, y3); see the module docstring."""

    #: "lookahead_m" [m]: the output point ahead of the axle; the default 0 means nominal d
    OPTIONS: ClassVar[Mapping[str, float]] = {**OUTER_OPTIONS, **SMC_OPTIONS, "lookahead_m": 0.0}

    @property
    def lookahead_m(self) -> float:
        """Look-ahead d of the output point [m]: the option, or else the nominal d."""
        return self.gains["lookahead_m"] or self.nominal.d

    def output(self, x_m: float, y_m: float, theta: float) -> tuple[float, float]:
        """Return (x3, y3) [m] for the midpoint pose (x_m, y_m, theta)."""
        d = self.lookahead_m
        return x_m + d * math.cos(theta), y_m + d * math.sin(theta)

    def jacobian(self, theta: float) -> tuple[Matrix2, Matrix2]:
        """Return B(theta) and dB/dtheta of (x3, y3) over (phi1, theta) [m/rad]."""
        r, b, d = self.nominal.r, self.nominal.b, self.lookahead_m
        sn, cs = math.sin(theta), math.cos(theta)
        return ((r * cs, b * cs - d * sn, r * sn, b * sn + d * cs),
                (-r * sn, -b * sn - d * cs, r * cs, b * cs - d * sn))
