"""MGCN: multiscale graph convolution over joint coordinates in the DCT domain (Zhou et al.).

Nodes are coordinates (joint-major: joint j's x, y, z are nodes 3j, 3j+1, 3j+2); features are DCT
coefficients of the padded sequence, lifted to `feature_dim`. Scales: s1 joints, s2 and s3 body
components. `forward` takes raw observed poses in mm and returns the future in mm, so the DCT,
padding and IDCT live inside the graph that gets exported.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

from model.dct import dct_matrix, padding_indices
from model.presets import MGCNConfig
from model.skeleton import Skeleton, get_skeleton

MM_PER_UNIT = 1000.0  # the network computes in metres: keeps tanh out of saturation on mm inputs
SCALES = ("s1", "s2", "s3")


def _coordinate_nodes(joint_positions: tuple[int, ...]) -> list[int]:
    return [3 * j + axis for j in joint_positions for axis in range(3)]


class GraphConv(nn.Module):
    """y = A (x W) + b with a learnable dense adjacency A over the nodes."""

    def __init__(self, nodes: int, in_features: int, out_features: int) -> None:
        super().__init__()
        bound = 1.0 / math.sqrt(out_features)
        self.weight = nn.Parameter(torch.empty(in_features, out_features).uniform_(-bound, bound))
        self.adjacency = nn.Parameter(torch.empty(nodes, nodes).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(out_features).uniform_(-bound, bound))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.adjacency @ (x @ self.weight)
        return y if self.bias is None else y + self.bias


class NodeFeatureBatchNorm(nn.BatchNorm1d):
    """Batch norm with statistics per (node, feature) pair, as the reference GCNs normalise."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (batch, nodes, features)
        return super().forward(x.flatten(1)).view_as(x)


class FoldedNorm(nn.Module):
    """Inference-time batch norm (and the preceding bias) as one per-(node, feature) scale and shift."""

    def __init__(self, scale: torch.Tensor, shift: torch.Tensor) -> None:
        super().__init__()
        self.register_buffer("scale", scale)
        self.register_buffer("shift", shift)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.scale + self.shift


class GraphConvLayer(nn.Module):
    """Graph convolution, batch norm over (node, feature), tanh, dropout."""

    def __init__(self, nodes: int, in_features: int, out_features: int, dropout: float) -> None:
        super().__init__()
        self.conv = GraphConv(nodes, in_features, out_features)
        self.norm = NodeFeatureBatchNorm(nodes * out_features)
        self.dropout = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.dropout(torch.tanh(self.norm(self.conv(x))))

    def fold_norm(self) -> None:
        """Replaces the batch norm by its running-statistics affine map, with the conv bias folded in."""
        norm = self.norm
        if not isinstance(norm, NodeFeatureBatchNorm):
            return
        features = self.conv.bias.numel()
        scale = norm.weight / torch.sqrt(norm.running_var + norm.eps)
        shift = norm.bias + (self.conv.bias.repeat(scale.numel() // features) - norm.running_mean) * scale
        self.conv.bias = None  # folded into the shift: no zero-add left in the exported graph
        self.norm = FoldedNorm(scale.detach().view(-1, features).clone(), shift.detach().view(-1, features).clone())


class ResidualGraphBlock(nn.Module):
    def __init__(self, nodes: int, features: int, dropout: float) -> None:
        super().__init__()
        self.layers = nn.Sequential(
            GraphConvLayer(nodes, features, features, dropout),
            GraphConvLayer(nodes, features, features, dropout),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.layers(x)


class ComponentMLP(nn.Module):
    """One two-layer MLP per body component, mapping that component's source nodes to its target nodes.

    Stored as two block-masked dense matrices over the node axis, so all components run in one
    matmul; the mask keeps each component's MLP separate. Serves both aggregation (joints ->
    component) and splitting (component -> joints).
    """

    def __init__(self, source_nodes: int, target_nodes: int, groups: list[tuple[list[int], list[int]]],
                 hidden: int) -> None:
        super().__init__()
        mask_in = torch.zeros(len(groups) * hidden, source_nodes)
        mask_out = torch.zeros(target_nodes, len(groups) * hidden)
        for c, (sources, targets) in enumerate(groups):
            mask_in[c * hidden:(c + 1) * hidden, sources] = 1.0
            mask_out[targets, c * hidden:(c + 1) * hidden] = 1.0
        self.register_buffer("mask_in", mask_in)
        self.register_buffer("mask_out", mask_out)
        fan_in = torch.tensor([len(s) for s, _ in groups]).repeat_interleave(hidden)[:, None].float()
        self.w_in = nn.Parameter((torch.rand_like(mask_in) * 2 - 1) / fan_in.sqrt() * mask_in)
        self.b_in = nn.Parameter(torch.zeros(len(groups) * hidden, 1))
        self.w_out = nn.Parameter((torch.rand_like(mask_out) * 2 - 1) / math.sqrt(hidden) * mask_out)
        self.b_out = nn.Parameter(torch.zeros(target_nodes, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (batch, source_nodes, features)
        hidden = torch.tanh((self.w_in * self.mask_in) @ x + self.b_in)
        return (self.w_out * self.mask_out) @ hidden + self.b_out


class ComponentMean(nn.Module):
    """Table V's ablation of STM: components are the mean of their joints, split back by copying."""

    def __init__(self, source_nodes: int, target_nodes: int, groups: list[tuple[list[int], list[int]]]) -> None:
        super().__init__()
        matrix = torch.zeros(target_nodes, source_nodes)
        for sources, targets in groups:
            for axis in range(3):
                src, dst = sources[axis::3], targets[axis::3]
                matrix[torch.tensor(dst)[:, None], torch.tensor(src)[None, :]] = 1.0 / len(src)
        self.register_buffer("matrix", matrix)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.matrix @ x


def _component_groups(members: tuple[tuple[int, ...], ...]) -> list[tuple[list[int], list[int]]]:
    """(member joints' nodes, component's nodes) per component."""
    return [(_coordinate_nodes(m), _coordinate_nodes((c,))) for c, m in enumerate(members)]


def _mlp(features: int, hidden: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(features, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
                         nn.Linear(hidden, features))


class CrossScaleBlock(nn.Module):
    """Adds source-scale features to the target scale through attention softmax(q_t k_s^T)."""

    def __init__(self, features: int, hidden: int) -> None:
        super().__init__()
        self.query = _mlp(features, hidden)
        self.key = _mlp(features, hidden)

    def forward(self, target: torch.Tensor, source: torch.Tensor) -> torch.Tensor:
        attention = torch.softmax(_rowwise(self.query, target) @ _rowwise(self.key, source).transpose(1, 2), dim=-1)
        return attention @ source


def _rowwise(mlp: nn.Module, x: torch.Tensor) -> torch.Tensor:
    """Runs a features -> features MLP on (batch * nodes, features): 2-D inputs export as Gemm with the bias fused."""
    return mlp(x.flatten(0, 1)).view_as(x)


class MGCN(nn.Module):
    def __init__(self, config: MGCNConfig) -> None:
        super().__init__()
        self.config = config
        skeleton: Skeleton = get_skeleton(config.skeleton)
        frames, features = config.sequence_frames, config.feature_dim
        s2, s3 = skeleton.components_s2, skeleton.components_s3
        nodes = {"s1": 3 * skeleton.num_used, "s2": 3 * len(s2), "s3": 3 * len(s3)}
        s3_over_s2 = [tuple(p) for p in skeleton.s3_to_s2]

        down = {"s2": _component_groups(s2), "s3": _component_groups(s3)}
        up = {
            "s2->s1": [(t, s) for s, t in _component_groups(s2)],
            "s3->s2": [(_coordinate_nodes((c,)), _coordinate_nodes(parts)) for c, parts in enumerate(s3_over_s2)],
            "s3->s1": [(t, s) for s, t in _component_groups(s3)],
        }
        up_used = ("s2->s1", "s3->s2") if config.decoder == "coarse_to_fine" else ("s2->s1", "s3->s1")
        up_nodes = {"s2->s1": ("s2", "s1"), "s3->s2": ("s3", "s2"), "s3->s1": ("s3", "s1")}

        def component_map(source: str, target: str, groups):
            if config.stm == "mean":
                return ComponentMean(nodes[source], nodes[target], groups)
            return ComponentMLP(nodes[source], nodes[target], groups, config.stm_hidden)

        self.aggregate = nn.ModuleDict({s: component_map("s1", s, down[s]) for s in ("s2", "s3")})
        self.split = nn.ModuleDict({k.replace("->", "_to_"): component_map(*up_nodes[k], up[k]) for k in up_used})
        self.encode = nn.ModuleDict({s: GraphConvLayer(nodes[s], frames, features, config.dropout) for s in SCALES})
        self.stacks = nn.ModuleList([
            nn.ModuleDict({
                s: nn.Sequential(*[ResidualGraphBlock(nodes[s], features, config.dropout)
                                   for _ in range(config.gcn_blocks)])
                for s in SCALES
            })
            for _ in range(config.sim_stacks)
        ])
        self.pairs = [(t, s) for t in SCALES for s in SCALES if t != s] if config.cross_scale else []
        self.cross = nn.ModuleList([
            nn.ModuleDict({f"{s}_to_{t}": CrossScaleBlock(features, config.cross_hidden) for t, s in self.pairs})
            for _ in range(config.sim_stacks)
        ])
        self.decode = nn.ModuleDict({s: GraphConv(nodes[s], features, frames) for s in SCALES})
        for decoder in self.decode.values():  # start near the global residual (zero velocity), not metres off
            with torch.no_grad():
                decoder.weight.mul_(1e-3)
                decoder.bias.zero_()

        dct = torch.tensor(dct_matrix(frames), dtype=torch.float32)
        self.register_buffer("dct", dct)
        self.register_buffer("idct", dct.T.contiguous())
        self.register_buffer("padding", torch.tensor(padding_indices(config.input_frames, config.horizon)))

    def fold_batch_norms(self) -> "MGCN":
        """Inference form for export: batch norms folded into scale-and-shift constants."""
        for layer in self.modules():
            if isinstance(layer, GraphConvLayer):
                layer.fold_norm()
        return self.eval()

    def forward_sequence(self, observed_mm: torch.Tensor) -> torch.Tensor:
        """(batch, input_frames, J*3) mm -> (batch, input_frames + horizon, J*3) mm, observed frames too."""
        padded = observed_mm.index_select(1, self.padding) / MM_PER_UNIT
        coefficients = (self.dct @ padded).transpose(1, 2)  # (batch, nodes, frames)
        inputs = {"s1": coefficients, **{s: self.aggregate[s](coefficients) for s in ("s2", "s3")}}
        h = {s: self.encode[s](inputs[s]) for s in SCALES}
        for gcn, cross in zip(self.stacks, self.cross):
            h = {s: gcn[s](h[s]) for s in SCALES}
            if self.pairs:
                added = {t: 0.0 for t in SCALES}
                for t, s in self.pairs:
                    added[t] = added[t] + cross[f"{s}_to_{t}"](h[t], h[s])
                h = {s: h[s] + added[s] for s in SCALES}
        out = {s: self.decode[s](h[s]) for s in SCALES}
        if self.config.decoder == "coarse_to_fine":
            s2 = out["s2"] + self.split["s3_to_s2"](out["s3"])
            s1 = out["s1"] + self.split["s2_to_s1"](s2)
        else:
            s1 = out["s1"] + self.split["s2_to_s1"](out["s2"]) + self.split["s3_to_s1"](out["s3"])
        coefficients = coefficients + s1  # global residual on the input DCT
        return (self.idct @ coefficients.transpose(1, 2)) * MM_PER_UNIT

    def forward(self, observed_mm: torch.Tensor) -> torch.Tensor:
        """(batch, input_frames, J*3) mm -> (batch, horizon, J*3) mm: the contract export and service rely on."""
        return self.forward_sequence(observed_mm)[:, self.config.input_frames:]
