r"""Barrier functions and their (higher-order) CBF rows.

A barrier is a *family* of `K` functions $h_k(t, x, \mathrm{env})$ of one shape whose
0-superlevel sets are safe (paper eq. (2)): `K` discs, `K` humans of a scene group, `K`
walls. Their values, active masks and HOCBF rows come from one `jax.vmap` over the
members, so compile time does not grow with `K`. Distance shapes read the robot's
position from the dynamics (`dynamics.position(x)`).

- class-K functions: :class:`Linear`, :class:`ClassK` (`_class_k.py`);
- the family interface and a wrapper for plain functions: :class:`AbstractBarrier`,
  :class:`Barrier` (`_base.py`);
- shapes: :class:`Circle`, :class:`GroupCircle`, :class:`Halfspace`,
  :class:`StateBounds` (`_shapes.py`);
- HOCBF rows of any relative degree: :class:`HOCBF`, :func:`hocbf_rows`,
  :func:`relative_degree` (`_hocbf.py`).

Each family labels its own rows (:meth:`HOCBF.row_labels`); the labels of all rows of
`U_c` are :func:`fscbf.constraints.feasible_row_labels`.
"""

from ._base import AbstractBarrier as AbstractBarrier
from ._base import Barrier as Barrier
from ._class_k import AbstractClassK as AbstractClassK
from ._class_k import ClassK as ClassK
from ._class_k import Linear as Linear
from ._hocbf import HOCBF as HOCBF
from ._hocbf import barrier_mask as barrier_mask
from ._hocbf import barrier_values as barrier_values
from ._hocbf import hocbf_rows as hocbf_rows
from ._hocbf import lie_derivatives as lie_derivatives
from ._hocbf import relative_degree as relative_degree
from ._shapes import Circle as Circle
from ._shapes import GroupCircle as GroupCircle
from ._shapes import Halfspace as Halfspace
from ._shapes import StateBounds as StateBounds

__all__ = [
    "HOCBF",
    "AbstractBarrier",
    "AbstractClassK",
    "Barrier",
    "Circle",
    "ClassK",
    "GroupCircle",
    "Halfspace",
    "Linear",
    "StateBounds",
    "barrier_mask",
    "barrier_values",
    "hocbf_rows",
    "lie_derivatives",
    "relative_degree",
]
