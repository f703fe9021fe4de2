"""The keyframe pose graph of ``ngm-slam``, optimised with Open3D's ``global_optimization``.

Nodes are keyframe poses ``T_W_C``; an edge ``(source, target, T_t_s, information)`` measures
the pose of keyframe ``source`` in keyframe ``target`` (odometry from tracking, or a verified
loop closure). Loop edges are *uncertain*: Levenberg-Marquardt with Open3D's line process
weighs each by a confidence and prunes those below ``edge_prune_threshold``, so a closure that
the rest of the graph contradicts is dropped rather than bending the map (robust loss).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Edge:
    """One relative-pose measurement between two keyframes."""

    source: int
    target: int
    T_t_s: np.ndarray
    information: np.ndarray
    loop: bool = False
    skip: bool = False
    """A second measurement between keyframes a few apart (``slam_closing``), certain as
    odometry; ``covisibility`` on the wire."""

    @property
    def kind(self) -> str:
        """The edge's kind on the wire (``update_graph``)."""
        return "loop" if self.loop else "covisibility" if self.skip else "odometry"


@dataclass
class KeyframeGraph:
    """Keyframe poses and the edges between them.

    Attributes:
        poses_W_C: keyframe id -> ``T_W_C`` (ids 0, 1, 2, ... in order of creation).
        edges: Odometry and loop edges.
        prune_threshold: Open3D's ``edge_prune_threshold``.
        max_correspondence_m: Open3D's ``max_correspondence_distance`` (the line process's
            scale).
    """

    poses_W_C: dict[int, np.ndarray] = field(default_factory=dict)
    edges: list[Edge] = field(default_factory=list)
    prune_threshold: float = 0.25
    max_correspondence_m: float = 0.05

    def loops(self) -> list[Edge]:
        """The loop edges."""
        return [e for e in self.edges if e.loop]

    def optimise(self) -> tuple[dict[int, np.ndarray], int]:
        """Optimised poses (keyframe 0 fixed) and the number of loop edges pruned (those are
        removed from the graph)."""
        import open3d as o3d

        reg = o3d.pipelines.registration
        ids = sorted(self.poses_W_C)
        index = {k: i for i, k in enumerate(ids)}
        graph = reg.PoseGraph()
        for k in ids:
            graph.nodes.append(reg.PoseGraphNode(np.asarray(self.poses_W_C[k], np.float64)))
        for e in self.edges:
            graph.edges.append(
                reg.PoseGraphEdge(
                    index[e.source], index[e.target], e.T_t_s, e.information, uncertain=e.loop
                )
            )
        option = reg.GlobalOptimizationOption(
            max_correspondence_distance=self.max_correspondence_m,
            edge_prune_threshold=self.prune_threshold,
            preference_loop_closure=1.0,
            reference_node=0,
        )
        with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
            reg.global_optimization(
                graph,
                reg.GlobalOptimizationLevenbergMarquardt(),
                reg.GlobalOptimizationConvergenceCriteria(),
                option,
            )
        kept = {(int(e.source_node_id), int(e.target_node_id)) for e in graph.edges}
        pruned = [
            e for e in self.edges if e.loop and (index[e.source], index[e.target]) not in kept
        ]
        gone = {id(e) for e in pruned}
        self.edges = [e for e in self.edges if id(e) not in gone]
        poses = {k: np.asarray(graph.nodes[index[k]].pose, np.float64) for k in ids}
        return poses, len(pruned)
