"""Where the ERLS model's assumptions hold: the links' angular rates along a motion against the
first clamped bending frequency (issue #21; JSON key ``rate_check`` of ``synth`` and ``study``)."""
from __future__ import annotations

import numpy as np

#: the rate-validity check (issue #21, docs/geometric_stiffness.md) on the ratio rho = largest
#: link rate along the motion / first clamped bending frequency (rad/s over rad/s):
#: - without geometric stiffening the model softens only (sqrt(w1^2 - W^2)): the spin-up beam's
#:   peak deflection was +0.4 % off at rho = 0.13, +7.9 % at 0.54, diverged at 1.07: warn above
#:   RATE_WARN_NO_GS (error ~ rho^2 / 4, ~0.3 %);
#: - with it the model is validated against a geometrically exact beam up to rho = 5.4 (peak
#:   within 1.5 %); above RATE_VALIDATED_GS the linear-in-u ERLS model (and the first-order
#:   axial force of the rigid motion) are untested: warn.
RATE_WARN_NO_GS = 0.1


RATE_VALIDATED_GS = 5.4


def rate_check(full, ref, n: int = 121) -> dict:
    """Largest link angular rate along ``ref`` (n points) over the first clamped bending
    frequency at q* (``FullModel.modes(clamped=True)``): the report and its warning (None when
    the model's assumptions hold).  JSON key ``rate_check`` of synth and study."""
    ts = np.linspace(0.0, float(ref.duration), int(n))
    best = (0.0, 0, 0.0)
    for t in ts:
        st = full.kin.state(np.asarray(ref.q(t), float))
        thd = np.abs((st.Z @ np.asarray(ref.qd(t), float))[2::3])
        k = int(np.argmax(thd))
        if thd[k] > best[0]:
            best = (float(thd[k]), k, float(t))
    w1 = 2 * np.pi * float(full.modes(full.mech.q_star, clamped=True)[0][0])
    ratio = best[0] / w1
    gs = bool(full.geometric_stiffness)
    warning = None
    if not gs and ratio > RATE_WARN_NO_GS:
        warning = (f"link {full.mech.links[best[1]].name} turns at {best[0]:.3g} rad/s = {ratio:.2f} x the "
                   f"first clamped frequency ({w1:.3g} rad/s) with geometric_stiffness off: the model "
                   f"misses the centrifugal stiffening (error ~{100 * ratio**2 / 4:.1f} %, divergent near 1); "
                   "set geometric_stiffness: true")
    elif gs and ratio > RATE_VALIDATED_GS:
        warning = (f"link {full.mech.links[best[1]].name} turns at {best[0]:.3g} rad/s = {ratio:.2f} x the "
                   f"first clamped frequency ({w1:.3g} rad/s), beyond the {RATE_VALIDATED_GS:g} x the "
                   "geometric stiffening is validated for (docs/geometric_stiffness.md): the linear ERLS "
                   "model may not hold")
    return {"max_link_rate_rad_s": best[0], "link": full.mech.links[best[1]].name, "at_s": best[2],
            "first_clamped_rad_s": w1, "rate_ratio": ratio, "geometric_stiffness": gs,
            "limit": RATE_VALIDATED_GS if gs else RATE_WARN_NO_GS, "warning": warning}


def format_rate_check(rc: dict) -> str:
    """One line of ``rate_check`` (+ its warning)."""
    line = (f"link rates: max {rc['max_link_rate_rad_s']:.3g} rad/s ({rc['link']}, t = {rc['at_s']:.3g} s) = "
            f"{rc['rate_ratio']:.3f} x the first clamped frequency {rc['first_clamped_rad_s']:.3g} rad/s "
            f"(geometric stiffness {'on' if rc['geometric_stiffness'] else 'off'}, limit {rc['limit']:g})")
    return line + (f"\n  WARNING: {rc['warning']}" if rc["warning"] else "")
