"""Experimental reference data used to check scenes.

Martin & Moyce (1952), "An experimental study of the collapse of liquid columns on a rigid
horizontal plane", Phil. Trans. R. Soc. Lond. A 244, 312-324: the square column (n^2 = 1) surge
front, as tabulated by Koshizuka & Oka (1996), "Moving-particle semi-implicit method for
fragmentation of incompressible fluid", Nucl. Sci. Eng. 123, 421-434 (their Fig. 7; the same
table PySPH ships in pysph/examples/db_exp_data.py). The table's abscissa is t sqrt(2 g / a);
here it is converted to T = t sqrt(g / a), the variable sphgraph logs.
"""
from __future__ import annotations

import math

_T_SQRT2G = [0.0, 0.381, 0.769, 1.153, 1.537, 1.935, 2.323, 2.719, 3.096]
_Z = [1.000, 1.111, 1.252, 1.505, 1.892, 2.241, 2.615, 3.003, 3.624]

MARTIN_MOYCE_SQUARE = [(t / math.sqrt(2.0), z) for t, z in zip(_T_SQRT2G, _Z)]


def martin_moyce_z(T: float) -> float | None:
    """Front Z = x_front / a at T = t sqrt(g/a), linearly interpolated; None outside the data."""
    pts = MARTIN_MOYCE_SQUARE
    if T < pts[0][0] or T > pts[-1][0]:
        return None
    for (t0, z0), (t1, z1) in zip(pts, pts[1:]):
        if t0 <= T <= t1:
            return z0 + (z1 - z0) * (T - t0) / (t1 - t0)
    return pts[-1][1]
