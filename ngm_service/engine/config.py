"""Settings of the engine worker: queues, scheduling and training mode."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field


class EngineConfig(BaseModel):
    """Queue bounds and the training schedule of the one worker that owns the map."""

    model_config = ConfigDict(frozen=True, extra="forbid", use_attribute_docstrings=True)

    mode: Literal["continuous", "lockstep"] = "continuous"
    """continuous: train whenever idle; lockstep: N_it steps per keyframe (reproducible)."""
    ack: Literal["accepted", "applied"] = "accepted"
    """When ingest is acknowledged. accepted: once validated, deduplicated and queued in the
    bounded in-memory ingest queue (the keyframe store is in memory too); applied: once the
    mapper stored the keyframe (waits for the training step in progress). Lockstep mode always
    acknowledges after the keyframe's training steps."""
    query_queue_size: int = Field(64, ge=1)
    """Pending queries before BUSY."""
    ingest_queue_size: int = Field(32, ge=1)
    """Pending keyframes / graph updates before BUSY."""
    query_timeout_s: float = Field(10.0, gt=0)
    """Deadline of a query inside the engine."""
    status_interval_s: float = Field(10.0, gt=0)
    """Seconds between the one-line status log messages."""
    slow_query_timeout_s: float = Field(300.0, gt=0)
    """Deadline of a mesh or render query inside the engine."""
    slow_queue_size: int = Field(8, ge=1)
    """Pending mesh / render queries before BUSY."""
    render_chunk_pixels: int = Field(16_384, ge=256)
    """Most pixels rendered per unit of work (fewer when a unit would take longer than
    ``slow_unit_s``); SDF queries, ingest and training are served between units."""
    slow_unit_s: float = Field(0.025, gt=0)
    """Target duration of one unit of a mesh or render query (a tile of the view, a batch of
    mesh blocks; sized from the units before it). The map lock is held for a unit, so an SDF
    query waits at most about this long for one."""
    slow_share: float = Field(0.33, gt=0, le=1)
    """While training runs, mesh and render units beyond their first ``slow_burst_s`` get at
    most this fraction of the worker's time (training and ingest the rest): the largest render
    or mesh slows training by about a third at most, never stalls it. 1: one unit per turn
    whatever its cost. Without training (no data, lockstep between keyframes, draining) slow
    queries run at full speed."""
    slow_burst_s: float = Field(5.0, ge=0)
    """The first seconds of work of a mesh or render run with training held back (a step
    only every ``max_train_gap_s``): a client waits for it, and a map's mesh is a few seconds
    of work (a 4-room apartment at 2 cm: ~4 s on a 2-core CPU; at 1/3 of the worker it took
    54.5 s). Beyond it, ``slow_share``: a huge render or mesh still cannot stall training."""
    slow_waits_for_repair: bool = True
    """A mesh or render waits for the priors a graph update left stale to be fused again
    (``map.prior_upkeep``: ~0.6 ms per field and contributing keyframe on a 2-core CPU; 200
    fields after a 4-room loop closure, ~2 s). Off: it starts once the keyframes and graph
    updates before it are applied and the repair goes on after it, but fields fused at drifted
    relative poses make double surfaces meanwhile (F1 0.88 instead of 0.97 there)."""
    repair_unit_s: float = Field(0.05, gt=0)
    """Target duration of one batch of that repair (fields fused again together, sized from
    the batches before; the map lock is held for a batch, so an SDF query waits at most about
    this long for one)."""
    repair_unit_waited_s: float = Field(0.2, gt=0)
    """The same while a mesh or render waits for the repair (``slow_waits_for_repair``):
    bigger batches read each stored view once for more fields (a 4-room loop closure, 199
    fields: ~3.0 s in batches of 5 fields, ~2.2 s in batches of 16 or more, 2-core CPU); an
    SDF query then waits up to about this long for a batch."""
    max_render_cost: int = Field(67_108_864, ge=1)
    """Largest render accepted, in pixel-samples: width x height x the samples of one ray
    (coarse surface search to the far plane, depth samples, normals: ``render_samples_per_ray``
    of the mapper). Beyond it the request is refused with INVALID_REQUEST before it is queued.
    The default (2^26) admits 640x480 with the cpu profile (183 samples per ray) and refuses
    1024x768 and 2048x2048. A 2-core CPU renders 0.4-1.5 M pixel-samples/s: the largest render
    takes one to three minutes there (within ``slow_query_timeout_s``)."""
    max_mesh_cells: int = Field(1_073_741_824, ge=1)
    """Largest mesh accepted, in voxels: the volume within reach of the map's fields (cubes of
    half a field radius that meet a field sphere) and within the requested bounds (all of it
    without bounds), over voxel_size_m^3. Beyond it the request is refused with
    INVALID_REQUEST before it is queued. The default (2^30, about a minute of meshing on a
    2-core CPU) admits a 2 cm mesh of 8,500 m^3, a 1 cm mesh of 1,070 m^3 and a 5 mm mesh of
    134 m^3 (a 5 mm mesh of the synthetic test room's fields, about 250 m^3, is refused)."""
    event_interval_s: float = Field(1.0, gt=0)
    """Least seconds between two 'training' map events."""
    query_thread: bool = True
    """Serve SDF and status queries on their own thread, concurrently with training (a query
    then waits only for map writes, not for a whole training step)."""
    query_batch_points: int = Field(16_384, ge=0)
    """SDF queries (without gradient) waiting together are answered by one evaluation of up to
    this many points (with the query thread; 0: one by one). Concurrent planners then share the
    fixed cost of a query instead of queueing behind each other's."""
    query_chunk_points: int = Field(16_384, ge=256)
    """With the query thread, SDF queries of more points (a quarter of it with gradients) are
    answered in chunks, the waiting smaller queries first between two chunks and the big
    queries in turn (round robin): a planner's 1,000-point query never waits for another
    client's 4M-point one. A query whose deadline passes between chunks is dropped (TIMEOUT).
    Chunks are sized to take about ``query_unit_s`` (``engine.sdf_chunks``)."""
    query_unit_s: float = Field(0.02, gt=0)
    """Target duration of one chunk of a big SDF query (at least 1.5x the fixed cost of an
    evaluation: a gradient query's is ~55 ms on a 2-core CPU)."""
    query_bulk_share: float = Field(0.4, gt=0, le=1)
    """While small SDF or status queries arrived within the last second, the chunks of big SDF
    queries get at most this fraction of the query thread's time (it waits for small queries
    between two chunks): below 0.5 a small query more often than not finds the thread free,
    instead of waiting for half a chunk. Without small queries the chunks run back to back.
    1: always back to back."""
    query_grace_s: float = Field(0.05, ge=0)
    """After answering a query, hold training this long so that the client's next query runs at
    once instead of waiting for a whole training step (0: train right away)."""
    worker_niceness: int = Field(10, ge=0, le=19)
    """Least Linux niceness of the worker thread (training, ingest, mesh/render units) and of
    the OpenMP team it starts: the query and receive threads keep the default priority, so a
    query arriving during a training step gets the cores first (1,000-point p99 while training
    18-26 -> 13 ms on a 2-core CPU). Other normal-priority work on the host (a SLAM front-end)
    also goes first. 0 keeps the default priority."""
    max_train_gap_s: float = Field(1.0, gt=0)
    """Under a continuous stream of queries, still run a training step at least this often."""
    idle_wait_s: float = Field(0.05, gt=0)
    """Longest sleep of the worker when it has nothing to do (wakes at once on a command)."""
    journal: bool = True
    """With a data dir: write every keyframe and graph update to the write-ahead log (fsynced)
    before it is acknowledged, and replay the log tail after the newest checkpoint at start."""
    writer_lease_s: float = Field(30.0, gt=0)
    """One front-end writes a map at a time: the first writer's lease lasts while its
    liveliness token is up and this long after it went or after its last ingest; meanwhile
    other writers get CONFLICT (``engine.writer_lease``)."""
    checkpoint_on_shutdown: bool = True
    """Write a checkpoint on a clean shutdown when a data dir is set."""
    stop_timeout_s: float = Field(20.0, gt=0)
    """Longest wait at shutdown for the queued work and the final checkpoint. Beyond it the
    service logs where the worker is and exits without them: the write-ahead log holds every
    acknowledged keyframe and graph update, the next start replays them. Below the 30 s a
    supervisor (Docker's ``stop_grace_period`` in our compose file) waits before SIGKILL."""
    warm_up_max_s: float = Field(300.0, ge=0)
    """Status reports the service ready only once the kernels compiled at start are done
    (training and queries at full speed), but at the latest this long after the start."""
    memory_high_water: float = Field(0.92, gt=0.0, le=1.0)
    """Fraction of the device's memory (GPU memory on cuda, RAM on cpu) in use at which new
    keyframes are refused with BUSY and status carries a warning, instead of running out."""
