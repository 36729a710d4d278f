"""Prolongation ``P`` and restriction ``Pᵀ`` between two levels of the hierarchy.

- :class:`BoxTransfer` — the masked trilinear ``P`` of the ``"box"`` hierarchy on lattice
  arrays (:mod:`voxlung.kernels.transfer`);
- :class:`PieceTransfer` — the composite ``P`` between node copies (CSR pattern, every
  weight ``1 / row length``; :mod:`voxlung.kernels.agglomerate`), with the two-column
  forms of the pair path (:mod:`voxlung.kernels.pair`).

Both offer ``restrict(r_fine, out_coarse)`` and ``prolong_add(x_coarse, out_fine)``
(``out_fine += P x_coarse``).
"""

from __future__ import annotations

import numpy as np

from voxlung.kernels import agglomerate as _ag
from voxlung.kernels import pair as _pair
from voxlung.kernels import transfer as _t

__all__ = ["BoxTransfer", "PieceTransfer"]


class BoxTransfer:
    """Lattice transfers of the ``"box"`` hierarchy (masked trilinear ``P`` and ``Pᵀ``)."""

    def __init__(self, fine_free, coarse_free):
        self.wf, self.wc = fine_free, coarse_free

    def restrict(self, rf, out):
        _t.restrict(rf, self.wf, self.wc, out)

    def prolong_add(self, xc, out):
        _t.prolong_add(xc, self.wc, self.wf, out)


class PieceTransfer:
    """Composite transfers (CSR ``P`` and ``Pᵀ`` between node copies). Only the pattern is
    stored (``p = (p_ptr, p_col)``, ``r = (r_ptr, r_row)``): every weight of the trilinear
    ``P`` is ``1 / row length`` (:func:`voxlung.kernels.agglomerate.prolong_add_rows`).

    ``layer_ptr`` given (compact hierarchies: fine rows sorted by lattice layer, no
    ``rowmap``): ``Pᵀ`` is not stored; the restriction scatters ``P``'s rows
    (:func:`voxlung.kernels.agglomerate.restrict_scatter`)."""

    def __init__(self, p, r, rowmap, fine_free, coarse_free, layer_ptr=None):
        self._p, self._rowmap = p[:2], rowmap  # empty: the identity (compact levels)
        self.layer_ptr = layer_ptr
        self._r = None if layer_ptr is not None else r[:2]
        self.wf = fine_free.reshape(-1, 3)
        self.wc = coarse_free

    @property
    def rowmap(self) -> np.ndarray:
        """Row of the fine vector array of each row of ``P`` (a new ``arange`` when the map
        is the identity, which is then not stored)."""
        if self._rowmap.size == 0:
            return np.arange(self._p[0].size - 1, dtype=np.int32)
        return self._rowmap

    @property
    def p(self):
        """``(p_ptr, p_col, p_w)``: CSR of ``P`` by fine row (weights rebuilt, a new array)."""
        return (*self._p, _ag.row_weights(self._p[0]))

    def restrict(self, rf, out):
        if self._r is None:
            _ag.restrict_scatter(self._p[0], self._p[1], self.layer_ptr, rf.reshape(-1, 3),
                                 self.wf, self.wc, out)
            return
        r_ptr, r_row = self._r
        _ag.restrict_rows(r_ptr, r_row, self._p[0], self._rowmap, rf.reshape(-1, 3), self.wf,
                          self.wc, out)

    def prolong_add(self, xc, out):
        p_ptr, p_col = self._p
        _ag.prolong_add_rows(p_ptr, p_col, self._rowmap, xc, self.wc, self.wf,
                             out.reshape(-1, 3))

    def restrict_pair(self, rf, out):
        """:meth:`restrict` on a pair (nodal shape + ``(2,)``; needs the stored ``Pᵀ``)."""
        r_ptr, r_row = self._r
        _pair.restrict_rows2(r_ptr, r_row, self._p[0], self.rowmap, rf.reshape(-1, 3, 2),
                             self.wf, self.wc, out)

    def prolong_add_pair(self, xc, out):
        """:meth:`prolong_add` on a pair (nodal shape + ``(2,)``)."""
        p_ptr, p_col = self._p
        _pair.prolong_add_rows2(p_ptr, p_col, self.rowmap, xc, self.wc, self.wf,
                                out.reshape(-1, 3, 2))
