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


PICK_ROWS_ON = frozenset({"cpu"})
"""Device types on which a step picks its valid rows out (a read of the mask, free on the
CPU) and updates only those; elsewhere every row is updated and the invalid ones written back
as they were (no host round trip; on CPU that costs ~3 ms a step in copies)."""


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
        valid: Tensor | None = None,
        *,
        distinct: bool = True,
    ) -> None:
        """Update the bank rows of ``field_ids`` from the gradients of ``leaves``.

        Args:
            bank: Holds parameters, moments and step counts.
            field_ids: ``[B]`` field ids the leaves were gathered for.
            leaves: name -> ``[B, ...]`` leaf tensors with ``.grad``.
            valid: Optional ``[B]`` bool rows to update; the others are written back with
                their old values bit for bit (a mask, not an index: no host round trip).
            distinct: ``field_ids`` are distinct. When False (a bank with fewer slots than
                rows), or on a device of ``PICK_ROWS_ON``, the valid rows are picked out
                first (data-dependent, a host sync).
        """
        if valid is not None and (not distinct or field_ids.device.type in PICK_ROWS_ON):
            field_ids, leaves, valid = _valid_rows(field_ids, leaves, valid)
        done = bank.iterations.index_select(0, field_ids)
        steps = done + 1 if valid is None else done + valid.to(done.dtype)
        bank.iterations.index_copy_(0, field_ids, steps)
        named = self._gather(bank, field_ids, leaves)
        # The fused kernel takes one tensor per field and parameter (B x 5 views, each with its
        # step count): cheap on the CPU, but on a card those views cost more host time than
        # the few batched ops of the reference arithmetic over all rows at once.
        fused = self._fused and field_ids.device.type == "cpu"
        if fused:
            try:
                self._fused_update(named, steps.clamp_min(1))
            except (AttributeError, RuntimeError, TypeError):  # no fused kernel for this device
                self._fused = fused = False
                named = self._gather(bank, field_ids, leaves)  # bank rows are untouched
        if not fused:
            self._update(named, steps.clamp_min(1))
        for name, p, _, m, v in named:
            new = (p, m, v)
            if valid is not None:  # invalid rows: the bank's own values again
                old = (bank.params[name], *bank.moments[name])
                new = tuple(
                    torch.where(_rows_mask(valid, t), t, o.index_select(0, field_ids))
                    for t, o in zip(new, old, strict=True)
                )
            bank.params[name].index_copy_(0, field_ids, new[0])
            bank.moments[name][0].index_copy_(0, field_ids, new[1])
            bank.moments[name][1].index_copy_(0, field_ids, new[2])

    @staticmethod
    def _gather(bank: FieldBank, field_ids: Tensor, leaves: dict[str, Tensor]) -> list:
        """``(name, params, grad, exp_avg, exp_avg_sq)`` rows, as fresh copies of the bank's."""
        named = []
        for name, leaf in leaves.items():
            if leaf.grad is None:
                continue
            m_all, v_all = bank.moments[name]
            named.append(
                (
                    name,
                    bank.params[name].index_select(0, field_ids),
                    leaf.grad.contiguous(),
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


def _rows_mask(valid: Tensor, t: Tensor) -> Tensor:
    """``valid [B]`` shaped to broadcast over ``t [B, ...]``."""
    return valid.view((-1,) + (1,) * (t.dim() - 1))


def _valid_rows(field_ids: Tensor, leaves: dict[str, Tensor], valid: Tensor):
    """Only the valid rows (ids, leaves with their gradients, mask): repeated ids are safe."""
    rows = torch.nonzero(valid, as_tuple=True)[0]
    picked = {}
    for name, leaf in leaves.items():
        p = leaf.detach()[rows]
        if leaf.grad is not None:
            p.grad = leaf.grad[rows]
        picked[name] = p
    return field_ids[rows], picked, None
