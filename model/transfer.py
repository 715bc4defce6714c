"""Start a network of one skeleton from a trained network of another: CMU from Human3.6M, joint by joint.

A network's feature weights (graph convolutions' feature matrices, cross-scale attention, the decoder's feature
maps) do not depend on the skeleton and carry over whole. What does (adjacencies over nodes, batch norm per node,
the component MLPs' node and block axes) carries over where the two skeletons share a joint, by name, and each
body component takes the other skeleton's component that shares most of its joints; the rest keeps its fresh
initialisation. Both skeletons must use the same axes (x lateral, y up), as Human3.6M and CMU do.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from model.mgcn import MGCN, ComponentMLP, GraphConv, NodeFeatureBatchNorm
from model.skeleton import Skeleton, get_skeleton

Map = np.ndarray | None  # for each target index the source index, -1 where none; None: the same index


def joint_map(source: Skeleton, target: Skeleton) -> np.ndarray:
    """For each of target's used joints, the same-named joint's position among source's used joints, or -1."""
    positions = {name: i for i, name in enumerate(source.used_names())}
    return np.array([positions.get(name, -1) for name in target.used_names()])


def component_map(source: tuple[tuple[int, ...], ...], target: tuple[tuple[int, ...], ...],
                  joints: np.ndarray) -> np.ndarray:
    """For each target component, the source component (not yet taken) that holds most of its joints."""
    if len(source) != len(target):
        raise ValueError(f"{len(target)} components against {len(source)}: no one-to-one map")
    owner = {joint: c for c, members in enumerate(source) for joint in members}
    taken: set[int] = set()
    chosen = []
    for members in target:
        shared = [owner[joints[j]] for j in members if joints[j] >= 0]
        free = [c for c in range(len(source)) if c not in taken]
        best = max(free, key=lambda c: (shared.count(c), -c))
        taken.add(best)
        chosen.append(best)
    return np.array(chosen)


def expanded(parts: np.ndarray, width: int) -> np.ndarray:
    """Index map of `width` consecutive entries per part (x, y, z of a joint; a component's hidden units)."""
    return np.array([part * width + k if part >= 0 else -1 for part in parts for k in range(width)])


def copied(target: torch.Tensor, source: torch.Tensor, maps: list[Map]) -> tuple[torch.Tensor, int]:
    """`target` with `source`'s values wherever every axis maps, and how many values that is."""
    kept, taken = [], []
    for axis, index in enumerate(maps):
        index = np.arange(target.shape[axis]) if index is None else index
        rows = np.nonzero(index >= 0)[0]
        kept.append(rows)
        taken.append(index[rows])
    out = target.clone()
    out[tuple(torch.as_tensor(i) for i in np.ix_(*kept))] = source[tuple(torch.as_tensor(i) for i in np.ix_(*taken))]
    return out, int(np.prod([len(rows) for rows in kept]))


def transfer_weights(source: MGCN, target: MGCN) -> float:
    """Fill `target` (another skeleton, the same sizes) from `source` in place; returns the fraction of target's
    values that came from source."""
    if source.config.representation != "positions" or target.config.representation != "positions":
        raise ValueError("networks transfer between skeletons for joint positions only")
    if source.config.stm != "mlp" or target.config.stm != "mlp":
        raise ValueError("networks transfer with the MLP single-scale transform only")
    same = dataclasses.replace(source.config, skeleton=target.config.skeleton, dropout=target.config.dropout)
    if same != target.config:
        raise ValueError(f"the networks differ in more than their skeleton: {source.config} against {target.config}")
    from_skeleton, to_skeleton = get_skeleton(source.config.skeleton), get_skeleton(target.config.skeleton)
    joints = joint_map(from_skeleton, to_skeleton)
    components = {"s2": component_map(from_skeleton.components_s2, to_skeleton.components_s2, joints),
                  "s3": component_map(from_skeleton.components_s3, to_skeleton.components_s3, joints)}
    nodes = {3 * len(joints): expanded(joints, 3), **{len(c) * 3: expanded(c, 3) for c in components.values()}}
    hidden = target.config.stm_hidden
    blocks = {len(c) * hidden: expanded(c, hidden) for c in components.values()}
    features = target.config.feature_dim
    sources = dict(source.named_modules())
    moved = total = 0
    with torch.no_grad():
        for name, module in target.named_modules():
            other = sources[name]
            own = dict(module.named_parameters(recurse=False)) | dict(module.named_buffers(recurse=False))
            theirs = dict(other.named_parameters(recurse=False)) | dict(other.named_buffers(recurse=False))
            for key, value in own.items():
                maps: list[Map] = [None] * value.dim()
                if isinstance(module, GraphConv) and key == "adjacency":
                    maps = [nodes[value.shape[0]]] * 2
                elif isinstance(module, NodeFeatureBatchNorm) and value.dim() == 1:
                    per_node = nodes[value.shape[0] // features]
                    maps = [expanded(per_node, features)]
                elif isinstance(module, ComponentMLP):
                    if key.startswith("mask"):
                        continue  # the target skeleton's own components
                    axes = {"w_in": (blocks, nodes), "b_in": (blocks, None), "w_out": (nodes, blocks),
                            "b_out": (nodes, None)}[key]
                    maps = [None if axis is None else axis[value.shape[i]] for i, axis in enumerate(axes)]
                elif value.shape != theirs[key].shape:
                    raise ValueError(f"{name}.{key}: {tuple(theirs[key].shape)} against {tuple(value.shape)}, "
                                     "a node axis this transfer does not know")
                result, count = copied(value, theirs[key], maps) if value.dim() else (theirs[key].clone(), 1)
                if isinstance(module, ComponentMLP) and key.startswith("w_"):
                    result = result * getattr(module, "mask" + key[1:])
                moved, total = moved + count, total + value.numel()
                value.copy_(result)
    return moved / max(total, 1)
