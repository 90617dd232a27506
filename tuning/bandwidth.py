"""Gao's bandwidth parameterisation of the ADRC gains (SPEC section 3, note on Table II).

ESO: (beta1, beta2, beta3) = (3 w_o, 3 w_o^2, w_o^3); law: Kp = w_c^2, Kd = 2 w_c;
TD critically damped at w_td: k1 = w_td^2, k2 = 2 w_td. All bandwidths in rad/s.
"""
from __future__ import annotations

import math

from ehss_sym.gains import ADRCGains


def adrc_from_bandwidths(w_o: float, w_c: float, w_td: float = 1000.0, b0: float = 1.0) -> ADRCGains:
    """ADRC gains from the observer, controller and TD bandwidths [rad/s]."""
    return ADRCGains(b0=b0, k1=w_td**2, k2=2 * w_td, beta1=3 * w_o, beta2=3 * w_o**2, beta3=w_o**3,
                     Kp=w_c**2, Kd=2 * w_c)


def bandwidths_of(g: ADRCGains) -> dict[str, float]:
    """(w_o, w_c, w_td) read back from the gains, each from its lowest-order gain.

    Also returns the relative mismatch of the other gains with the family (0 for a member).
    """
    w_o, w_c, w_td = g.beta1 / 3, math.sqrt(g.Kp), math.sqrt(g.k1)
    mismatch = max(abs(g.beta2 / (3 * w_o**2) - 1), abs(g.beta3 / w_o**3 - 1), abs(g.Kd / (2 * w_c) - 1),
                   abs(g.k2 / (2 * w_td) - 1))
    return {"w_o": w_o, "w_c": w_c, "w_td": w_td, "family_mismatch": mismatch}
