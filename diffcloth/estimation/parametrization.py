"""The fitted parameterization (:class:`LogMaterial`) and the fits' start material."""

from __future__ import annotations

from collections.abc import Sequence

import torch

from ..material import Material, list_presets


def mean_material(names: Sequence[str] | None = None) -> Material:
    """The element-wise mean of the presets ``names`` (default: all ten Wang 2011 fabrics)."""
    return Material.mean([Material.preset(n) for n in (names or list_presets())])


class LogMaterial:
    """The structured log-parameterization of a reference material (module docstring).

    ``params`` is ``[a (), sigma (4,), s (6, 4), beta (), b (3, 5)]`` (float64, zero at the
    reference, leaves that require grad); for column j of stretching sample (row) i::

        density          = d0 * exp(a)
        c11, c22, c33    = S0_ij * exp(sigma_j + s_ij)       (same sign as S0_ij)
        c12              = sqrt(c11 c22) * tanh(atanh(r0_i) + sigma_1 + s_i1),
                           r0_i = S0_i,12 / sqrt(S0_i,11 S0_i,22)
        bending          = B0 * exp(beta + b)

    ``sigma`` (one log-scale per stretching column: c11, c12 (as a correlation), c22, c33)
    and ``beta`` (one for the bending table) are the few scale factors: they keep the
    reference's relative structure over the samples. The Wang fabrics differ mostly by such
    column scales (c11 and c22 span 12 to 2000 N/m while c33 spans 14 to 105), which a single
    scale cannot follow. ``s`` and ``b`` are the per-entry log-deviations from that
    structure. The c12 form
    keeps ``c11 c22 > c12^2`` for every stretching sample, so no iterate can make the implicit
    step matrix indefinite through c12 (c12 may change sign, as it does across the Wang
    fabrics). :attr:`groups` names the parameter groups (``density``, ``scales``,
    ``entries``); :meth:`material` builds the :class:`Material` (differentiable in
    ``params``); :meth:`vector` / :meth:`set_vector` flatten them to :attr:`num_params` (45).
    """

    def __init__(self, reference: Material):
        self.reference = reference
        d0 = reference.effective_density().detach()
        s0 = reference.effective_stretching().detach()
        b0 = reference.effective_bending().detach()
        self._ref = (d0, s0, b0)
        prod = s0[:, 0] * s0[:, 2]
        self._c12_tanh = bool((prod > 0).all())
        if self._c12_tanh:
            r0 = (s0[:, 1] / prod.sqrt()).clamp(-0.999, 0.999)
            self._z0 = torch.atanh(r0)
        zeros = [torch.zeros((), dtype=d0.dtype), torch.zeros(4, dtype=d0.dtype),
                 torch.zeros_like(s0), torch.zeros((), dtype=d0.dtype), torch.zeros_like(b0)]
        self.params = [t.requires_grad_(True) for t in zeros]
        a, sigma, s, beta, b = self.params
        self.groups = {"density": [a], "scales": [sigma, beta], "entries": [s, b]}

    @property
    def num_params(self) -> int:
        return sum(p.numel() for p in self.params)

    def material(self, params: Sequence[torch.Tensor] | None = None) -> Material:
        a, sigma, s, beta, b = self.params if params is None else params
        d0, s0, b0 = self._ref
        scaled = s0 * torch.exp(sigma + s)
        if self._c12_tanh:
            c12 = (scaled[:, 0] * scaled[:, 2]).sqrt() * torch.tanh(self._z0 + sigma[1]
                                                                    + s[:, 1])
            stretching = torch.stack([scaled[:, 0], c12, scaled[:, 2], scaled[:, 3]], dim=1)
        else:
            stretching = scaled
        return Material(density=d0 * torch.exp(a), stretching=stretching,
                        bending=b0 * torch.exp(beta + b), name="estimate")

    def vector(self) -> torch.Tensor:
        return torch.cat([p.detach().reshape(-1) for p in self.params])

    def unflatten(self, vec: torch.Tensor) -> list[torch.Tensor]:
        out, k = [], 0
        for p in self.params:
            out.append(vec[k:k + p.numel()].reshape(p.shape))
            k += p.numel()
        return out

    def set_vector(self, vec: torch.Tensor) -> None:
        with torch.no_grad():
            for p, v in zip(self.params, self.unflatten(vec), strict=True):
                p.copy_(v)


def start_material(scene) -> Material:
    """The fits' start: the mean of the ten fabrics, with the multipliers, ``thicken`` and
    damping of the scene's first cloth material (as its conf would load the mean)."""
    mean, m = mean_material(), scene.cloths[0].material
    return Material(mean.density, mean.stretching, mean.bending, thicken=m.thicken,
                    damping=m.damping, density_mult=m.density_mult,
                    stretching_mult=m.stretching_mult, bending_mult=m.bending_mult,
                    name="mean")
