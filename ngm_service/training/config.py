"""Settings of the training step (defaults = the paper's multi-view supervision)."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field


class TrainingConfig(BaseModel):
    """Sampling budget, loss weights and optimizer of one training step."""

    model_config = ConfigDict(frozen=True, extra="forbid", use_attribute_docstrings=True)

    iterations_per_frame: int = Field(5, ge=0)
    """N_it: training steps per incoming frame in lockstep mode."""
    fields_per_step: int = Field(32, ge=1)
    """N_f: fields sampled per step (half from the currently observed ones)."""
    rays_per_field: int = Field(512, ge=1)
    """N_r: rays per sampled field."""
    uniform_samples: int = Field(8, ge=1)
    """N_up: stratified samples over the sphere segment of each ray."""
    depth_samples: int = Field(16, ge=0)
    """N_dp: stratified samples in [l_obs - tau, l_obs + tau]."""
    visibility_points: int = Field(20, ge=4)
    """Sphere points used to test the visibility of a field in a keyframe."""
    observed_fraction: float = Field(0.5, ge=0, le=1)
    """Share of the sampled fields drawn from those seen in the current frame."""
    color_weight: float = Field(1.0, ge=0)
    """lambda_color (L1)."""
    depth_weight: float = Field(1.0, ge=0)
    """lambda_depth (Huber)."""
    huber_delta_m: float = Field(0.05, gt=0)
    """Huber delta of the depth loss, metres."""
    freespace_weight: float = Field(40.0, ge=0)
    """lambda_fs."""
    tsdf_weight: float = Field(50.0, ge=0)
    """lambda_tsdf."""
    termination_gate: float = Field(0.8, ge=0, le=1)
    """Colour and depth losses only on rays whose rendered termination exceeds this."""
    learning_rate: float = Field(1e-3, gt=0)
    """Adam learning rate."""
    weight_decay: float = Field(1e-5, ge=0)
    """Adam (coupled L2) weight decay."""
    adam_eps: float = Field(1e-15, gt=0)
    """Adam epsilon."""
    adam_betas: tuple[float, float] = (0.9, 0.999)
    """Adam betas."""
    seed: int = 0
    """Seed of the training sampler."""
