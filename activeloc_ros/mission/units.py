"""Unit conversions between the YAML file and the model (degrees in the file, radians inside)."""

import math


def fov_rad_to_deg(fov_rad: float) -> float:
    """
    Return the shortest decimal degree value whose ``math.radians`` is exactly `fov_rad`.

    This keeps ``fov_deg`` in the canonical YAML readable (70.0, not 70.00000000000001) and
    makes the degree/radian conversion an exact round trip. Falls back to math.degrees.
    """
    fov_rad = float(fov_rad)
    approx = math.degrees(fov_rad)
    candidates = [round(approx, k) for k in range(18)]
    below = above = approx
    for _ in range(8):
        below = math.nextafter(below, -math.inf)
        above = math.nextafter(above, math.inf)
        candidates += [below, above]
    exact = [d for d in candidates + [approx] if math.radians(d) == fov_rad]
    if not exact:
        return approx
    return min(exact, key=lambda d: (len(repr(d)), abs(d - approx)))
