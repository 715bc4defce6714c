"""MGCN: multiscale graph convolution over joint coordinates in the DCT domain (Zhou et al.).

Nodes are coordinates (joint-major: joint j's x, y, z are nodes 3j, 3j+1, 3j+2); features are DCT
coefficients of the padded sequence, lifted to `feature_dim`. Scales: s1 joints, s2 and s3 body
components. The network is the paper's three parts, as submodules:

- `stm` (single-scale transform): per-component MLPs from joints to components (down) and, in the
  decoder, from component features back to joint nodes (up);
- `sim` (scale interaction): stacks of per-scale residual GCNs followed by cross-scale attention
  between adjacent scales (s1 <-> s2 <-> s3), each stack with a residual around it;
- `decoder` (Eq. 9): coarse to fine over features on s1 nodes, then one graph convolution to DCT.

`forward` takes raw observed poses in mm and returns the future in mm, so the DCT, padding and IDCT
live inside the graph that gets exported.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

from model.dct import dct_matrix, padding_indices
from model.fast_cpu import Dropout, node_matmul, tanh
from model.presets import MGCNConfig
from model.skeleton import Skeleton, get_angle_nodes, get_skeleton

MM_PER_UNIT = 1000.0  # the network computes in metres: keeps tanh out of saturation on mm inputs
SCALES = ("s1", "s2", "s3")
# Cross-scale links (source, target) and their weights λ, as in the authors' code: only adjacent
# scales talk; s2, which hears from two neighbours, takes half of each.
CROSS_SCALE_WEIGHTS: dict[tuple[str, str], float] = {
    ("s2", "s1"): 1.0, ("s1", "s2"): 0.5, ("s3", "s2"): 0.5, ("s2", "s3"): 1.0,
}


def _coordinate_nodes(joint_positions: tuple[int, ...]) -> list[int]:
    return [3 * j + axis for j in joint_positions for axis in range(3)]


class GraphConv(nn.Module):
    """y = A (x W) [+ b] with a learnable dense adjacency A over the nodes."""

    def __init__(self, nodes: int, in_features: int, out_features: int, bias: bool = True) -> None:
        super().__init__()
        bound = 1.0 / math.sqrt(out_features)
        self.weight = nn.Parameter(torch.empty(in_features, out_features).uniform_(-bound, bound))
        self.adjacency = nn.Parameter(torch.empty(nodes, nodes).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(out_features).uniform_(-bound, bound)) if bias else None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return node_matmul(self.adjacency, x @ self.weight, self.bias)


class NodeFeatureBatchNorm(nn.BatchNorm1d):
    """Batch norm with statistics per (node, feature) pair, as the reference GCNs normalise."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (batch, nodes, features)
        return super().forward(x.flatten(1)).view_as(x)


class GraphConvLayer(nn.Module):
    """Graph convolution, batch norm over (node, feature), tanh, dropout."""

    def __init__(self, nodes: int, in_features: int, out_features: int, dropout: float) -> None:
        super().__init__()
        # no bias: batch norm subtracts each (node, feature)'s batch mean, so a bias would get no gradient
        self.conv = GraphConv(nodes, in_features, out_features, bias=False)
        self.norm = NodeFeatureBatchNorm(nodes * out_features)
        self.dropout = Dropout(dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.dropout(tanh(self.norm(self.conv(x))))


class ResidualGraphBlock(nn.Module):
    def __init__(self, nodes: int, features: int, dropout: float) -> None:
        super().__init__()
        self.layers = nn.Sequential(
            GraphConvLayer(nodes, features, features, dropout),
            GraphConvLayer(nodes, features, features, dropout),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.layers(x)


Groups = list[tuple[list[int], list[int]]]  # (source nodes, target nodes) per component


class ComponentMLP(nn.Module):
    """One two-layer MLP per body component, mapping that component's source nodes to its target nodes.

    Stored as two block-masked dense matrices over the node axis, so all components run in one
    matmul; the mask keeps each component's MLP separate. Serves both aggregation (joints ->
    component) and splitting (component -> joints).
    """

    def __init__(self, source_nodes: int, target_nodes: int, groups: Groups, hidden: int,
                 output_bias: bool = True) -> None:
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
        self.b_out = nn.Parameter(torch.zeros(target_nodes, 1)) if output_bias else None

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (batch, source_nodes, features)
        hidden = tanh(node_matmul(self.w_in * self.mask_in, x, self.b_in))
        return node_matmul(self.w_out * self.mask_out, hidden, self.b_out)


class ComponentMean(nn.Module):
    """Table V's ablation of STM: each component node is the mean of its joints' nodes on the same axis (x, y, z
    of a position, or of a rotation), split back by copying."""

    def __init__(self, groups: Groups, source_axes: list[int], target_axes: list[int]) -> None:
        super().__init__()
        matrix = torch.zeros(len(target_axes), len(source_axes))
        for sources, targets in groups:
            for axis in range(3):
                src = [n for n in sources if source_axes[n] == axis]
                dst = [n for n in targets if target_axes[n] == axis]
                if src and dst:
                    matrix[torch.tensor(dst)[:, None], torch.tensor(src)[None, :]] = 1.0 / len(src)
        self.register_buffer("matrix", matrix)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return node_matmul(self.matrix, x)


@dataclass(frozen=True)
class NodeLayout:
    """The s1 graph's nodes and each s2/s3 component's s1 nodes: the used joints' coordinates for positions,
    the moving exp-map dimensions for angles; `unit` is what one network unit is in input units."""

    nodes: int
    components: dict[str, list[list[int]]]
    axes: list[int]  # each s1 node's axis (x, y or z of a position or a rotation)
    unit: float


def node_layout(skeleton: Skeleton, representation: str) -> NodeLayout:
    if representation == "positions":
        components = {"s2": skeleton.components_s2, "s3": skeleton.components_s3}
        nodes = 3 * skeleton.num_used
        return NodeLayout(nodes, {s: [_coordinate_nodes(m) for m in maps] for s, maps in components.items()},
                          [n % 3 for n in range(nodes)], MM_PER_UNIT)
    angles = get_angle_nodes(skeleton.name)
    return NodeLayout(len(angles.dims), {"s2": angles.component_nodes(angles.components_s2),
                                         "s3": angles.component_nodes(angles.components_s3)},
                      [d % 3 for d in angles.dims], 1.0)


class SingleScaleTransform(nn.Module):
    """STM: joints -> components (`down`, on DCT inputs) and components -> joints (`up`, on features)."""

    def __init__(self, layout: NodeLayout, config: MGCNConfig) -> None:
        super().__init__()
        down: dict[str, Groups] = {
            scale: [(nodes, _coordinate_nodes((c,))) for c, nodes in enumerate(groups)]
            for scale, groups in layout.components.items()
        }

        def component_map(source_axes: list[int], target_axes: list[int], groups: Groups,
                          output_bias: bool) -> nn.Module:
            if config.stm == "mean":
                return ComponentMean(groups, source_axes, target_axes)
            return ComponentMLP(len(source_axes), len(target_axes), groups, config.stm_hidden, output_bias)

        component_axes = {s: [0, 1, 2] * len(g) for s, g in down.items()}
        # `down` feeds a graph convolution and batch norm, which cancels a per-node bias: it gets none
        self.down = nn.ModuleDict({s: component_map(layout.axes, component_axes[s], g, output_bias=False)
                                   for s, g in down.items()})
        self.up = nn.ModuleDict({s: component_map(component_axes[s], layout.axes, [(t, src) for src, t in g],
                                                  output_bias=True)
                                 for s, g in down.items()})

    def scales(self, coefficients: torch.Tensor) -> dict[str, torch.Tensor]:
        """s1 DCT coefficients -> every scale's coefficients."""
        return {"s1": coefficients, **{s: self.down[s](coefficients) for s in ("s2", "s3")}}


def _mlp(features: int, hidden: int, output_bias: bool = True) -> nn.Sequential:
    return nn.Sequential(nn.Linear(features, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
                         nn.Linear(hidden, features, bias=output_bias))


def _rowwise(mlp: nn.Module, x: torch.Tensor) -> torch.Tensor:
    """Runs a features -> features MLP on (batch * nodes, features): 2-D inputs export as Gemm with the bias fused."""
    return mlp(x.flatten(0, 1)).view_as(x)


class CrossScaleBlock(nn.Module):
    """Source-scale features for every target node through attention softmax(h_t h_s^T) over source nodes."""

    def __init__(self, features: int, hidden: int) -> None:
        super().__init__()
        self.target_embedding = _mlp(features, hidden)
        # no output bias: h_t . b is the same for every source node of a row, which the softmax cancels
        self.source_embedding = _mlp(features, hidden, output_bias=False)

    def attention(self, target: torch.Tensor, source: torch.Tensor) -> torch.Tensor:
        """(batch, target nodes, source nodes); each row sums to one."""
        scores = _rowwise(self.target_embedding, target) @ _rowwise(self.source_embedding, source).transpose(1, 2)
        return torch.softmax(scores, dim=-1)

    def forward(self, target: torch.Tensor, source: torch.Tensor) -> torch.Tensor:
        return self.attention(target, source) @ source


class ScaleInteraction(nn.Module):
    """One SIM stack: a residual GCN per scale, then λ-weighted cross-scale blocks, with a residual around it."""

    def __init__(self, nodes: dict[str, int], config: MGCNConfig) -> None:
        super().__init__()
        self.gcn = nn.ModuleDict({
            s: nn.Sequential(*[ResidualGraphBlock(nodes[s], config.feature_dim, config.dropout)
                               for _ in range(config.gcn_blocks)])
            for s in SCALES
        })
        links = CROSS_SCALE_WEIGHTS if config.cross_scale else {}
        self.cross = nn.ModuleDict({f"{s}_to_{t}": CrossScaleBlock(config.feature_dim, config.cross_hidden)
                                    for s, t in links})
        self.links = dict(links)

    def forward(self, h: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        g = {s: self.gcn[s](h[s]) for s in SCALES}
        mixed = dict(g)
        for (s, t), weight in self.links.items():
            mixed[t] = mixed[t] + weight * self.cross[f"{s}_to_{t}"](g[t], g[s])
        return {s: h[s] + mixed[s] for s in SCALES}


class CoarseToFineDecoder(nn.Module):
    """Eq. 9: component features are split onto s1 nodes and fused coarse to fine, then decoded to DCT.

    coarse_to_fine: out = D1(h1 + D2(up2(h2) + D3(up3(h3))));
    parallel (Table V's ablation, same parameters): out = D1(h1 + D2(up2(h2)) + D3(up3(h3))).
    """

    def __init__(self, joint_nodes: int, config: MGCNConfig) -> None:
        super().__init__()
        features = config.feature_dim
        self.coarse_to_fine = config.decoder == "coarse_to_fine"
        self.fuse = nn.ModuleDict({s: GraphConv(joint_nodes, features, features) for s in ("s2", "s3")})
        self.to_dct = GraphConv(joint_nodes, features, config.sequence_frames)
        with torch.no_grad():  # start near the global residual (zero velocity), not metres off
            self.to_dct.weight.mul_(1e-3)
            self.to_dct.bias.zero_()

    def forward(self, h1: torch.Tensor, up2: torch.Tensor, up3: torch.Tensor) -> torch.Tensor:
        if self.coarse_to_fine:
            fused = h1 + self.fuse["s2"](up2 + self.fuse["s3"](up3))
        else:
            fused = h1 + self.fuse["s2"](up2) + self.fuse["s3"](up3)
        return self.to_dct(fused)


class MGCN(nn.Module):
    def __init__(self, config: MGCNConfig) -> None:
        super().__init__()
        self.config = config
        layout = node_layout(get_skeleton(config.skeleton), config.representation)
        self.unit = layout.unit
        frames, features = config.sequence_frames, config.feature_dim
        nodes = {"s1": layout.nodes, **{s: 3 * len(groups) for s, groups in layout.components.items()}}
        self.stm = SingleScaleTransform(layout, config)
        self.encode = nn.ModuleDict({s: GraphConvLayer(nodes[s], frames, features, config.dropout) for s in SCALES})
        self.sim = nn.ModuleList([ScaleInteraction(nodes, config) for _ in range(config.sim_stacks)])
        self.decoder = CoarseToFineDecoder(nodes["s1"], config)

        dct = torch.tensor(dct_matrix(frames), dtype=torch.float32)
        self.register_buffer("dct", dct)
        self.register_buffer("idct", dct.T.contiguous())
        self.register_buffer("padding", torch.tensor(padding_indices(config.input_frames, config.horizon)))

    def features(self, coefficients: torch.Tensor) -> dict[str, torch.Tensor]:
        """Input DCT (batch, joint nodes, frames) -> every scale's SIM output features."""
        inputs = self.stm.scales(coefficients)
        h = {s: self.encode[s](inputs[s]) for s in SCALES}
        for stack in self.sim:
            h = stack(h)
        return h

    def forward_sequence(self, observed_mm: torch.Tensor) -> torch.Tensor:
        """(batch, input_frames, J*3) mm -> (batch, input_frames + horizon, J*3) mm, observed frames too.

        The DCT, the global residual and the IDCT stay in float32 under a bf16 autocast: in bf16 a pose
        of a metre would carry millimetres of rounding error; only the residual network runs in bf16.
        """
        with torch.autocast(observed_mm.device.type, enabled=False):
            padded = observed_mm.to(self.dct.dtype).index_select(1, self.padding) / self.unit
            coefficients = node_matmul(self.dct, padded).transpose(1, 2)  # (batch, nodes, frames)
        h = self.features(coefficients)
        residual = self.decoder(h["s1"], self.stm.up["s2"](h["s2"]), self.stm.up["s3"](h["s3"]))
        with torch.autocast(observed_mm.device.type, enabled=False):
            # the global residual, then the IDCT
            return node_matmul(self.idct, (coefficients + residual.to(coefficients.dtype)).transpose(1, 2)) * self.unit

    def forward(self, observed_mm: torch.Tensor) -> torch.Tensor:
        """(batch, input_frames, J*3) mm -> (batch, horizon, J*3) mm: the contract export and service rely on."""
        return self.forward_sequence(observed_mm)[:, self.config.input_frames:]
