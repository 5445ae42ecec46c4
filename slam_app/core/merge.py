"""Two mapping sessions into one pose graph (``slam-app merge``).

Every keyframe of the second session looks for its place among the first session's keyframes
(Scan Context), each candidate verified by the loop closure's ICP; the verified places give the
second session's frame in the first's (the transform most of them agree on), and one graph
holds both sessions' own edges (odometry, loops and the IMU edges that summarise their IMU
factors, as their runs weighed them) and the
``inter_session`` edges, which GNC may reject like loops. The first session's frame is kept
(the prior stays on its first keyframe). Node ids: the first session's keyframe ids, then the
second's shifted by the first's keyframe count.

Pure: sessions in, poses and edges out; reading and writing the runs is ``pipelines/merge.py``'s.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from slam_app.config import LoopConfig
from slam_app.graph.pose_graph import Edge, PoseGraph
from slam_app.loop.descriptors import shift_to_yaw
from slam_app.loop.search import nearest_places, yaw_transform
from slam_app.loop.submap import submap_points
from slam_app.loop.verify import VerifyParams, verify_loop


@dataclass(frozen=True, eq=False)
class Session:
    """One mapping run as the merge sees it: keyframe poses (K, 4, 4) in its own frame
    (optimised), their scans (lidar frame), place descriptors (K, rings, sectors), stamps and
    the run's own accepted edges between its keyframe ids."""

    T_world_lidar: np.ndarray
    scans: Sequence[np.ndarray]
    descriptors: np.ndarray
    stamps: np.ndarray
    edges: list[Edge]


@dataclass(frozen=True, eq=False)
class MergeResult:
    """``T_world_lidar``: the merged graph's optimised poses (first session's frame) by node id;
    ``offset``: the second session's first node id; ``T_a_b``: the second session's frame in the
    first's, from the verified places (before the batch); ``inter_session``: every verified
    edge, GNC's verdict in ``accepted``."""

    T_world_lidar: dict[int, np.ndarray]
    offset: int
    T_a_b: np.ndarray
    graph: PoseGraph
    inter_session: list[Edge]
    stats: dict = field(default_factory=dict)


#: Verified places that must agree on the second session's frame before it is joined.
MIN_AGREEING_PLACES = 2
#: At most this many of the verified places (spread over them) measure whether two candidate
#: frames agree: the comparison costs candidates^2 x this, not candidates^3.
AGREEMENT_PLACES = 16


class NoOverlap(ValueError):
    """The sessions share no verified place."""


def inter_session_edges(a: Session, b: Session, loop: LoopConfig, offset: int) -> tuple[list[Edge], dict]:
    """Every keyframe of ``b`` against ``a``: the verified places as ``inter_session`` edges
    (from a's keyframe to b's node ``offset + j``), and the counts."""
    params = VerifyParams(tuple(loop.icp_correspondence_schedule_m), loop.min_fitness, loop.max_rmse_m,
                          effective_points=loop.effective_points, voxel_size=loop.icp_voxel_m)
    half = loop.submap_keyframes // 2
    edges: list[Edge] = []
    stats = {"candidates": 0, "verified": 0, "accepted": 0}  # verified: ICP runs; accepted: passed
    robust = None if loop.robust_kernel.value == "none" else loop.robust_kernel.value
    ring_keys = a.descriptors.mean(axis=2)
    for j in range(len(b.scans)):
        places = nearest_places(b.descriptors[j], a.descriptors, ring_keys, loop.ring_key_candidates)
        if not places or places[0][1] > loop.max_descriptor_distance:
            continue
        k, distance, shift = places[0]
        stats["candidates"] += 1
        yaw = shift_to_yaw(shift, a.descriptors.shape[2])
        source = submap_points(b.T_world_lidar, b.scans, j, loop.submap_keyframes - 1, 0)
        target = submap_points(a.T_world_lidar, a.scans, k, half, half)
        result = verify_loop(source, target, yaw_transform(-yaw), params)
        stats["verified"] += 1
        if not result.accepted:
            continue
        stats["accepted"] += 1
        edges.append(Edge(k, offset + j, "inter_session", result.T_target_source, result.quality.information,
                          robust=robust, robust_param=loop.robust_param,
                          info={"descriptor_distance": distance, "fitness": result.quality.fitness,
                                "inlier_rmse": result.quality.inlier_rmse}))
    return edges, stats


def consensus_alignment(a: Session, b: Session, edges: list[Edge], offset: int,
                        max_distance_m: float = 1.0) -> tuple[np.ndarray, int]:
    """``T_a_b`` that most edges agree on (each edge gives one: ``T_a(k) T_k_j inv(T_b(j))``),
    the best-fitting of that group, and how many agree. Two agree when they put every verified
    keyframe of ``b`` within ``max_distance_m`` of each other (so a small rotation far from b's
    origin counts as what it moves there)."""
    candidates = [a.T_world_lidar[e.i] @ e.T_i_j @ np.linalg.inv(b.T_world_lidar[e.j - offset]) for e in edges]
    places = np.stack([b.T_world_lidar[e.j - offset][:3, 3] for e in edges])  # in b's frame
    places = places[np.unique(np.linspace(0, len(places) - 1, AGREEMENT_PLACES).astype(int))]  # spread, bounded
    placed = np.stack([places @ T[:3, :3].T + T[:3, 3] for T in candidates])  # (candidate, place, 3)
    spread = np.linalg.norm(placed[:, None] - placed[None, :], axis=3).max(axis=2)  # (candidate, candidate)
    support = list((spread <= max_distance_m).sum(axis=1))
    best = max(range(len(candidates)), key=lambda i: (support[i], edges[i].info["fitness"]))
    return candidates[best], support[best]


def merge_sessions(a: Session, b: Session, loop: LoopConfig, final_iterations: int = 100,
                   gnc_inlier_probability: float = 0.99) -> MergeResult:
    """One graph over both sessions; raises NoOverlap when no place of ``b`` verifies in ``a``."""
    offset = len(a.scans)
    edges, stats = inter_session_edges(a, b, loop, offset)
    if not edges:
        raise NoOverlap(f"none of the second session's {len(b.scans)} keyframes was found in the first session "
                        f"({stats['candidates']} candidates, none verified): the sessions share no place")
    T_a_b, support = consensus_alignment(a, b, edges, offset)
    if support < MIN_AGREEING_PLACES:
        raise NoOverlap(f"{len(edges)} places of the second session verified in the first, but no "
                        f"{MIN_AGREEING_PLACES} of them agree on where it lies: not enough to join them")
    graph = PoseGraph(gnc_inlier_probability=gnc_inlier_probability)
    for k, T in enumerate(a.T_world_lidar):
        graph.add_node(k, float(a.stamps[k]), T)
    for j, T in enumerate(b.T_world_lidar):
        graph.add_node(offset + j, float(b.stamps[j]), T_a_b @ T)
    for edge in a.edges:
        graph.add_edge(edge)
    for edge in b.edges:
        graph.add_edge(Edge(edge.i + offset, edge.j + offset, edge.kind, edge.T_i_j, edge.information, edge.robust,
                            edge.robust_param, edge.accepted, dict(edge.info)))
    for edge in edges:
        graph.add_edge(edge)
    poses = graph.optimize_batch(final_iterations)
    kept = sum(e.accepted for e in edges)
    if kept == 0:
        raise NoOverlap(f"GNC rejected all {len(edges)} verified places between the sessions: nothing joins them")
    stats.update({"kept_by_gnc": kept, "rejected_by_gnc": len(edges) - kept, "alignment_support": support})
    return MergeResult(poses, offset, T_a_b, graph, edges, stats)


def moved_with_keyframes(stamps: np.ndarray, poses: np.ndarray, keyframe_stamps: np.ndarray,
                         T_before: np.ndarray, T_after: np.ndarray) -> np.ndarray:
    """Every scan pose (N, 4, 4) moved with the correction of the last keyframe at or before
    it (the first keyframe for scans before every keyframe): ``T_after(kf) inv(T_before(kf)) T``."""
    index = np.clip(np.searchsorted(keyframe_stamps, stamps, side="right") - 1, 0, len(keyframe_stamps) - 1)
    corrections = T_after @ np.linalg.inv(T_before)
    return corrections[index] @ poses
