"""Row-sparse Adam over the field bank: only the sampled fields' rows move.

Each field has its own step count (``bank.iterations``), so bias correction is right for fields
created late or sampled rarely (the research code shares one count). Weight decay is classic
coupled L2, as ``torch.optim.Adam(weight_decay=...)``. The update follows ``torch.optim.Adam``'s
arithmetic; rows of fields outside ``field_ids`` are never written, so they stay bit-identical.
"""

from __future__ import annotations

import torch
from torch import Tensor

from ngm_service.map.field_bank import FieldBank


def leaf_params(bank: FieldBank, field_ids: Tensor) -> dict[str, Tensor]:
    """Gathered parameter rows of ``field_ids`` as fresh leaf tensors that require grad."""
    return {k: v.requires_grad_() for k, v in bank.gather_params(field_ids).items()}


class MaskedAdam:
    """Adam on gathered rows with per-field step counts.

    Args:
        lr: Learning rate.
        betas: ``(beta1, beta2)``.
        eps: Added to the denominator.
        weight_decay: Coupled L2 coefficient.
    """

    def __init__(
        self,
        lr: float = 1e-3,
        betas: tuple[float, float] = (0.9, 0.999),
        eps: float = 1e-15,
        weight_decay: float = 0.0,
    ) -> None:
        self.lr = lr
        self.beta1, self.beta2 = betas
        self.eps = eps
        self.weight_decay = weight_decay
        self._fused = hasattr(torch, "_fused_adam_")

    @torch.no_grad()
    def step(
        self,
        bank: FieldBank,
        field_ids: Tensor,
        leaves: dict[str, Tensor],
        rows: Tensor | None = None,
    ) -> None:
        """Update the bank rows of ``field_ids`` from the gradients of ``leaves``.

        Args:
            bank: Holds parameters, moments and step counts.
            field_ids: ``[B]`` unique field ids the leaves were gathered for.
            leaves: name -> ``[B, ...]`` leaf tensors with ``.grad``.
            rows: Optional ``[b]`` positions in ``field_ids`` to write back (e.g. to skip
                padding rows); default all.
        """
        if rows is not None:
            field_ids = field_ids[rows]
        steps = bank.iterations.index_select(0, field_ids) + 1
        bank.iterations.index_copy_(0, field_ids, steps)
        named = self._gather(bank, field_ids, leaves, rows)
        if self._fused:
            try:
                self._fused_update(named, steps)
            except (AttributeError, RuntimeError, TypeError):  # no fused kernel for this device
                self._fused = False
                named = self._gather(bank, field_ids, leaves, rows)  # bank rows are untouched
        if not self._fused:
            self._update(named, steps)
        for name, p, _, m, v in named:
            bank.params[name].index_copy_(0, field_ids, p)
            bank.moments[name][0].index_copy_(0, field_ids, m)
            bank.moments[name][1].index_copy_(0, field_ids, v)

    @staticmethod
    def _gather(bank: FieldBank, field_ids: Tensor, leaves: dict[str, Tensor], rows) -> list:
        """``(name, params, grad, exp_avg, exp_avg_sq)`` rows, as fresh copies of the bank's."""
        named = []
        for name, leaf in leaves.items():
            if leaf.grad is None:
                continue
            g = leaf.grad if rows is None else leaf.grad[rows]
            m_all, v_all = bank.moments[name]
            named.append(
                (
                    name,
                    bank.params[name].index_select(0, field_ids),
                    g.contiguous(),
                    m_all.index_select(0, field_ids),
                    v_all.index_select(0, field_ids),
                )
            )
        return named

    def _fused_update(self, named: list, steps: Tensor) -> None:
        """``torch._fused_adam_`` on per-field row views, each with its own step count."""
        stepf = [s.reshape(()) for s in steps.to(torch.float32).split(1)]
        lists: tuple[list, list, list, list, list] = ([], [], [], [], [])
        for _, p, g, m, v in named:
            for b in range(p.shape[0]):
                for lst, t in zip(lists[:4], (p, g, m, v), strict=True):
                    lst.append(t[b])
                lists[4].append(stepf[b])
        torch._fused_adam_(
            lists[0],
            lists[1],
            lists[2],
            lists[3],
            [],
            lists[4],
            lr=self.lr,
            beta1=self.beta1,
            beta2=self.beta2,
            weight_decay=self.weight_decay,
            eps=self.eps,
            amsgrad=False,
            maximize=False,
        )

    def _update(self, named: list, steps: Tensor) -> None:
        """Reference arithmetic of ``torch.optim.Adam`` (used where no fused kernel exists)."""
        stepf = steps.to(torch.float64)
        bc1 = (1 - self.beta1**stepf).float()
        bc2_sqrt = torch.sqrt(1 - self.beta2**stepf).float()
        for _, p, g, m, v in named:
            shape = (-1,) + (1,) * (p.dim() - 1)
            if self.weight_decay:
                g = g.add(p, alpha=self.weight_decay)
            m.mul_(self.beta1).add_(g, alpha=1 - self.beta1)
            v.mul_(self.beta2).addcmul_(g, g, value=1 - self.beta2)
            denom = (v.sqrt() / bc2_sqrt.view(shape)).add_(self.eps)
            p.addcdiv_(m, denom * (bc1.view(shape) / self.lr), value=-1.0)
