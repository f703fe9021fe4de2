"""All fields of the map as stacked tensors, field dimension first, evaluated in batches.

Per field: a hash encoding (table ``[C, L, T]``; a batch of tables is gathered through its flat
1-D view, channel c at a fixed offset) -> Linear -> ReLU -> Linear -> (r, g, b, s),
s = SDF / tau. The MLP runs as batched matmuls with points innermost (``[B, D, N]``).
Slots are preallocated and the capacity grows by a quarter (at least 8) when it runs out. The
bank also holds the per-field Adam moments (``moments``) so that growth, removal and
checkpoints stay in one place.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor

from ngm_service.core.growth import grown
from ngm_service.map import pair_inference
from ngm_service.map.bank_state import check_prior, check_shapes
from ngm_service.map.config import MapConfig
from ngm_service.map.encoding import make_encoding
from ngm_service.map.prior import FieldPrior

PARAM_NAMES = ("table", "w1", "b1", "w2", "b2")
OUT_DIM = 4


class FieldBank:
    """Stacked parameters and poses of every field.

    Attributes:
        radius_m: Field sphere radius r.
        truncation_m: tau; the raw network output s is SDF / tau.
        device: Device of every tensor.
        capacity: Allocated slots.
        alive: ``[C]`` bool, slot holds a live field.
        T_W_F: ``[C, 4, 4]`` float32 world pose of each field (rotation + centre).
        parent: ``[C]`` long parent keyframe id (-1 for free slots).
        iterations: ``[C]`` long training steps each field took (= its Adam step count).
        serial: ``[C]`` long creation number of the slot's current field (detects reuse).
        version: Incremented whenever fields are added, removed or moved.
        params: name -> ``[C, ...]`` parameters (``PARAM_NAMES``).
        moments: name -> ``(exp_avg, exp_avg_sq)``, like ``params``.
        shift: ``[C, L, 3]`` per-field random lattice shifts (not trained).
        prior: The explicit TSDF prior grids (``map.prior``), None when off; outputs are then
            prior + network, and the network's output layer starts at zero.
    """

    def __init__(self, cfg: MapConfig, device: torch.device | str = "cpu", seed: int = 0):
        self.cfg = cfg
        self.radius_m = float(cfg.field_radius_m)
        self.truncation_m = float(cfg.truncation_m)
        self.device = torch.device(device)
        self.encoding = make_encoding(cfg.encoding)
        self.encoding.place(self.device)
        self.hidden_dim = cfg.hidden_dim
        self._gen = torch.Generator().manual_seed(seed)
        self.version = 0
        self._alive_count: tuple[int, int] | None = None  # (version, count)
        self._next_serial = 0
        self.capacity = 0
        self.alive = torch.zeros(0, dtype=torch.bool, device=self.device)
        self.T_W_F = torch.zeros(0, 4, 4, device=self.device)
        self.parent = torch.zeros(0, dtype=torch.long, device=self.device)
        self.iterations = torch.zeros(0, dtype=torch.long, device=self.device)
        self.serial = torch.zeros(0, dtype=torch.long, device=self.device)
        self.shift = torch.zeros(0, self.encoding.levels, 3, device=self.device)
        self.params = {k: torch.zeros((0, *s), device=self.device) for k, s in self._shapes()}
        self.moments = {k: (v.clone(), v.clone()) for k, v in self.params.items()}
        self.prior = (
            FieldPrior(cfg.prior, self.radius_m, self.device) if cfg.prior.enabled else None
        )
        self._grow(cfg.initial_capacity)

    # ----------------------------------------------------------------------------- layout
    def _shapes(self) -> list[tuple[str, tuple[int, ...]]]:
        enc, H = self.encoding, self.hidden_dim
        return [
            ("table", (enc.features, enc.levels, enc.table_size)),
            ("w1", (H, enc.out_dim)),
            ("b1", (H,)),
            ("w2", (OUT_DIM, H)),
            ("b2", (OUT_DIM,)),
        ]

    def _grow(self, capacity: int) -> None:
        """Reallocate every per-slot tensor to ``capacity`` rows (new rows free)."""
        extra = capacity - self.capacity
        if extra <= 0:
            return

        def pad(t: Tensor, fill: float = 0) -> Tensor:
            return grown(t, capacity, fill)

        self.alive = pad(self.alive, False)
        self.T_W_F = pad(self.T_W_F)
        self.T_W_F[self.capacity :] = torch.eye(4, device=self.device)
        self.parent = pad(self.parent, -1)
        self.iterations = pad(self.iterations)
        self.serial = pad(self.serial, -1)
        self.shift = pad(self.shift)
        # One tensor at a time, each old one released before the next is grown: the peak is
        # the bank plus its largest tensor's new rows, not the old and the new bank at once
        # (on a card, a quarter more than the bank would otherwise be needed twice over).
        for k in list(self.params):
            self.params[k] = pad(self.params[k])
            self.moments[k] = (pad(self.moments[k][0]), self.moments[k][1])
            self.moments[k] = (self.moments[k][0], pad(self.moments[k][1]))
        if self.prior is not None:
            self.prior.grow(capacity)
        self.capacity = capacity

    def _init_rows(self, n: int) -> dict[str, Tensor]:
        """Fresh independent random parameters for ``n`` fields (torch.nn.Linear init)."""
        g = self._gen
        enc = self.encoding
        out: dict[str, Tensor] = {}
        out["table"] = torch.randn(n, *self._shapes()[0][1], generator=g) * enc.cfg.init_scale
        for w, b, fan_in in (("w1", "b1", enc.out_dim), ("w2", "b2", self.hidden_dim)):
            bound = 1.0 / math.sqrt(fan_in)
            shape_w = dict(self._shapes())[w]
            out[w] = (torch.rand(n, *shape_w, generator=g) * 2 - 1) * bound
            out[b] = (torch.rand(n, shape_w[0], generator=g) * 2 - 1) * bound
        if self.prior is not None:  # a residual on the prior: zero at start
            out["w2"].zero_()
            out["b2"].zero_()
        return out

    # ------------------------------------------------------------------------- fields
    def alive_ids(self) -> Tensor:
        """``[n]`` long ids of the live fields (ascending)."""
        return torch.nonzero(self.alive, as_tuple=True)[0]

    def alive_count(self) -> int:
        """Number of live fields, read from the device once per :attr:`version` (the hot
        paths size their shapes by it without a host round trip per call)."""
        if self._alive_count is None or self._alive_count[0] != self.version:
            self._alive_count = (self.version, int(self.alive.sum()))
        return self._alive_count[1]

    def centers_W(self) -> Tensor:
        """``[C, 3]`` field centres in world (rows of free slots are meaningless)."""
        return self.T_W_F[:, :3, 3]

    def add_fields(self, centers_W: Tensor, parent_ids: Tensor | Sequence[int]) -> Tensor:
        """Create fields with identity orientation at ``centers_W [n, 3]``.

        Args:
            centers_W: ``[n, 3]`` world centres.
            parent_ids: ``[n]`` parent keyframe ids.

        Returns:
            ``[n]`` long slot ids of the new fields.
        """
        centers_W = torch.as_tensor(centers_W, dtype=torch.float32).reshape(-1, 3)
        n = centers_W.shape[0]
        if n == 0:
            return torch.zeros(0, dtype=torch.long, device=self.device)
        free = torch.nonzero(~self.alive, as_tuple=True)[0]
        if free.numel() < n:
            cap = max(self.capacity, 1)
            while cap - self.capacity + free.numel() < n:
                cap += max(8, cap // 4)  # x1.25: a slot with the prior is ~2.9 MB
            self._grow(cap)
            free = torch.nonzero(~self.alive, as_tuple=True)[0]
        ids = free[:n]
        for k, v in self._init_rows(n).items():
            self.params[k][ids] = v.to(self.device)
            self.moments[k][0][ids] = 0
            self.moments[k][1][ids] = 0
        self.shift[ids] = self.encoding.shift_init(n, self._gen).to(self.device)
        if self.prior is not None:
            self.prior.clear(ids)
        T = torch.eye(4, device=self.device).repeat(n, 1, 1)
        T[:, :3, 3] = centers_W.to(self.device)
        self.T_W_F[ids] = T
        self.parent[ids] = torch.as_tensor(parent_ids, dtype=torch.long, device=self.device)
        self.iterations[ids] = 0
        self.serial[ids] = torch.arange(n, device=self.device) + self._next_serial
        self._next_serial += n
        self.alive[ids] = True
        self.version += 1
        return ids

    def remove_fields(self, ids: Tensor | Sequence[int]) -> None:
        """Free the slots of fields ``ids`` (their parameters are reinitialised on reuse)."""
        ids = torch.as_tensor(ids, dtype=torch.long, device=self.device)
        if ids.numel() == 0:
            return
        self.alive[ids] = False
        self.parent[ids] = -1
        self.serial[ids] = -1
        self.version += 1

    def set_poses(self, ids: Tensor, T_W_F: Tensor) -> None:
        """Set the world poses of fields ``ids [m]`` to ``T_W_F [m, 4, 4]``."""
        ids = torch.as_tensor(ids, dtype=torch.long, device=self.device)
        self.T_W_F[ids] = torch.as_tensor(T_W_F, dtype=torch.float32).to(self.device)
        self.version += 1

    # --------------------------------------------------------------------- evaluation
    def gather_params(self, field_ids: Tensor) -> dict[str, Tensor]:
        """Copies of the parameter rows of ``field_ids`` (rows aligned with the ids)."""
        return {k: v.index_select(0, field_ids) for k, v in self.params.items()}

    def to_unit_cube(self, field_ids: Tensor, p_W: Tensor) -> Tensor:
        """World points ``[B, N, 3]`` -> each field's unit-cube coordinates ``[B, N, 3]``.

        The result is a transposed view of a ``[B, 3, N]`` tensor: the index maths reads each
        coordinate as a contiguous row, which lets the compiled kernel vectorise its first pass.
        """
        T = self.T_W_F.index_select(0, field_ids)
        R_t = T[:, :3, :3].transpose(1, 2)
        p_F = torch.bmm(R_t, (p_W - T[:, None, :3, 3]).transpose(1, 2))  # R^T (p - t), [B, 3, N]
        return (p_F * (0.5 / self.radius_m) + 0.5).transpose(1, 2)

    def forward(
        self,
        field_ids: Tensor,
        p_W: Tensor,
        params: dict[str, Tensor] | None = None,
        *,
        compile_new_shapes: bool = True,
        with_coverage: bool = False,
    ) -> Tensor | tuple[Tensor, Tensor]:
        """Raw outputs ``(r, g, b, s)`` of fields ``field_ids [B]`` at ``p_W [B, N, 3]``.

        Args:
            field_ids: ``[B]`` long slot ids.
            p_W: ``[B, N, 3]`` world points (equal N per field; pad outside).
            params: Optional gathered rows (e.g. leaf tensors for training), aligned with
                ``field_ids``; None evaluates the bank's own rows.
            compile_new_shapes: With compile on, a new (B, N) may trigger a cold compile
                (seconds); False runs such shapes eager.
            with_coverage: Also return the prior's coverage ``[B, N]`` (ones without prior).

        Returns:
            ``[B, N, 4]`` (prior + network with the prior on), and the coverage if asked.
        """
        field_ids = torch.as_tensor(field_ids, dtype=torch.long, device=self.device)
        if params is None:
            params = self.gather_params(field_ids)
        u = self.to_unit_cube(field_ids, p_W)
        shift = self.shift.index_select(0, field_ids)
        feat = self.encoding.encode(u, params["table"], shift, compile_new_shapes)
        # bias added in place: baddbmm would expand it into a copy of h first (autograd
        # keeps bmm's inputs, not its output, so the in-place add and relu are safe)
        h = torch.bmm(params["w1"], feat).add_(params["b1"][:, :, None]).relu_()
        out = torch.baddbmm(params["b2"][:, :, None], params["w2"], h).transpose(1, 2)
        if self.prior is None:
            return (out, torch.ones_like(out[..., 3])) if with_coverage else out
        B, N = out.shape[:2]
        s, rgb, cov = self.prior.sample(field_ids.repeat_interleave(N), u.reshape(-1, 3))
        out = out + torch.cat([rgb, s[:, None]], dim=1).reshape(B, N, 4)
        return (out, cov.reshape(B, N)) if with_coverage else out

    @torch.no_grad()
    def infer(self, field_ids: Tensor, p_W: Tensor, *, compile_new_shapes: bool = False) -> Tensor:
        """:meth:`forward` without autograd.

        Uses the compiled kernels for shapes already compiled (the training batch, or those of
        :meth:`warm_up`); by default a new shape runs eager instead of stalling on a compile.
        """
        return self.forward(field_ids, p_W, compile_new_shapes=compile_new_shapes)

    def infer_pairs(
        self,
        field: Tensor,
        p_W: Tensor,
        *,
        compile_new_shapes: bool = False,
        prior: Tensor | None = None,
    ) -> Tensor:
        """``[P, 4]`` raw outputs of field ``field[i]`` at ``p_W[i]`` (no padding, no autograd;
        see ``map.pair_inference``; ``prior``: the prior there, read already)."""
        return pair_inference.infer_pairs(
            self, field, p_W, allow_new=compile_new_shapes, prior=prior
        )

    def warm_up_pairs(self, wait: bool = False) -> None:
        """Compile (when enabled) :meth:`infer_pairs` for its fixed bucket sizes."""
        pair_inference.warm_up_pairs(self, wait)

    def warm_up(self, n_fields: int, n_points: int) -> None:
        """Compile (when enabled) the ``[n_fields, n_points]`` shape, e.g. a query chunk size."""
        ids = torch.zeros(n_fields, dtype=torch.long, device=self.device)
        p_W = torch.zeros(n_fields, n_points, 3, device=self.device)
        self.infer(ids, p_W, compile_new_shapes=True)
        self.encoding.wait_compiled()

    # ---------------------------------------------------------------------- state
    def state_dict(self) -> dict:
        """Everything needed to restore the bank (tensors on CPU)."""
        cpu = {k: v.cpu() for k, v in self.params.items()}
        return {
            "capacity": self.capacity,
            "version": self.version,
            "next_serial": self._next_serial,
            "alive": self.alive.cpu(),
            "T_W_F": self.T_W_F.cpu(),
            "parent": self.parent.cpu(),
            "iterations": self.iterations.cpu(),
            "serial": self.serial.cpu(),
            "shift": self.shift.cpu(),
            "params": cpu,
            "moments": {k: (m.cpu(), v.cpu()) for k, (m, v) in self.moments.items()},
            "generator": self._gen.get_state(),
            "prior": None if self.prior is None else self.prior.state_dict(),
        }

    def load_state_dict(self, d: dict) -> None:
        """Restore from :meth:`state_dict` (same configuration).

        Raises:
            IncompatibleState: The state's tables or MLPs have other shapes than these settings
                give (e.g. another number of encoding levels); nothing is changed.
        """
        check_shapes(dict(self._shapes()), self.encoding.levels, d)
        check_prior(self.prior is not None, d)
        dev = self.device
        self.capacity = int(d["capacity"])
        self.version = int(d["version"])
        self._alive_count = None  # a stored version may repeat the current one
        self._next_serial = int(d["next_serial"])
        for name in ("alive", "T_W_F", "parent", "iterations", "serial", "shift"):
            setattr(self, name, d[name].to(dev).clone())
        self.params = {k: v.to(dev).clone() for k, v in d["params"].items()}
        self.moments = {
            k: (m.to(dev).clone(), v.to(dev).clone()) for k, (m, v) in d["moments"].items()
        }
        self._gen.set_state(d["generator"])
        if self.prior is not None:
            self.prior.load_state_dict(d["prior"])

    def memory_mb(self) -> float:
        """Allocated bytes of parameters, moments and per-slot buffers, MiB."""
        tensors = [
            *self.params.values(),
            *(t for mv in self.moments.values() for t in mv),
            self.shift,
            self.T_W_F,
            self.alive,
            self.parent,
            self.iterations,
            self.serial,
        ]
        prior = 0 if self.prior is None else self.prior.memory_bytes()
        return (sum(t.numel() * t.element_size() for t in tensors) + prior) / 2**20
