"""V2EDA: Vision-to-Echo Data Alignment (paper Sec. IV, Alg. 1, eqs. (23)-(27)).

V2EDA maps the detector's normalised box ``b = [x_c, y_c, w, h]`` (eq. (9)) and the UAV crop
``i_c`` (eq. (10), 64x64 RGB) of one camera frame to the BS angles ``(theta^(v), phi^(v))`` [rad]
of the visual sensing information (VSI), without any depth measurement.

Architecture (``variant="full"``, ``l_vis = 16``, batch ``B``; ``G = 4`` cells per crop side,
``N = G^2 = 16`` cell tokens plus one global token per stream, ``T = N + 1``)::

    box b (B, 4) --W_b^emb--> --ResMLP--> g_0 (B, l)                       global geo token: the whole box
    box b --cell footprints--> b_j (B, N, 4) --W_b^emb, + E_j--> --ResMLP--> g_1..N   cell geo tokens
    f_geo = [g_0, g_1..N]                                                   (B, T, l)
    crop i_c (B, 3, 64, 64) --CNN--> (B, l, G, G) --flatten--> c_1..N (B, N, l); c_0 = mean_j c_j
    f_sem = ResMLP([c_0, c_1..N])                                           (B, T, l)
    eq. (23): Q1 = f_geo,0 W_Q^geo, K1 = f_geo W_K^geo, V1 = f_sem W_V^sem
              f_1 = f_geo,0 + Softmax(Q1 K1^T / sqrt(l)) V1                 weights (B, 1, T) -> (B, l)
    eq. (24): Q2 = f_sem,0 W_Q^sem, K2 = f_geo W_K^geo (= K1), V2 = f_geo W_V^geo
              f_2 = f_sem,0 + Softmax(Q2 K2^T / sqrt(l)) V2                 weights (B, 1, T) -> (B, l)
    eq. (25): f_fuse = f_1 * f_2 (element-wise)                             (B, l)
    W^pro:    (a, b) = Sigmoid(MLP_{l-8-2}(f_fuse))                         (B, 2), in [0, 1]
    eqs. (26)-(27): theta = a (theta_max - theta_min) + theta_min, likewise phi [rad]

Why the token sets (docs/reference.md section 2): the authors' code gives each stream ONE token, so each
softmax is over a single score and equals 1; both blocks collapse to their value projections and
W_Q, W_K never receive a gradient. Here both streams carry ``T`` tokens that are spatially aligned:
sem token ``j >= 1`` is the CNN feature of crop cell ``j`` (a ``G x G`` grid over the crop), and geo
token ``j`` embeds the image footprint of the same cell, ``b_j = [x_c + u_j w, y_c + v_j h, w/G, h/G]``
with the cell-centre offsets ``u_j, v_j`` in ``(-1/2, 1/2)`` (the crop is the tight box crop of eq. (10)),
plus a learned cell embedding ``E_j`` (N, l): boxes are a few percent of the image wide, so the
footprints alone differ too little for the scores to separate the cells at initialisation. With that
alignment the paper's own choice of queries/keys/values is meaningful: eq. (23) lets the geometry
decide which cells' semantics to retrieve (geo-geo scores, sem values); eq. (24) is the usual
cross-attention in which semantic queries retrieve geometry.

Token 0 of each stream is the global token (the whole box; the crop feature averaged over the cells,
which is the authors' single token) and it is the query whose output is read, like a ``[CLS]`` token;
each block adds the usual Transformer residual connection to its query. So the single-token form is
the special case "all weight on token 0, no residual", and the attention can add what the cells say
on top of it. Two other readouts were trained first (30-epoch runs, same data and seed, validation
flights; docs/models.md): the mean over all ``N`` cell queries without residual (the first shipped
form, 1.55 / 3.53 deg az / el) lost to the single-token form (1.48 / 3.10); this form reached 1.23 / 3.22.

Notes against the paper's text: Alg. 1 lists ``W_K^sem`` among the parameters, but eqs. (23)-(24)
never use it (eq. (24) reuses ``K_1``); we follow the equations, so that matrix does not exist here.
The paper calls the output map ``W^pro`` a linear projection; like the authors' code we use a
16-8-2 MLP (docs/reference.md section 2). The residual connection and the global readout token are ours
(the paper's eqs. (23)-(24) have neither; its single-token blocks need neither).

Ablations (paper Sec. VI-A; the single-token one after the authors' code, docs/reference.md section 2), selected
by ``variant``:

* ``"nocrop"``: box only (w/o ``i_c``): ``f_fuse = ResMLP(W_b^emb b)`` (one token), no CNN.
* ``"concat"``: w/o fusion: ``f_fuse = Linear_{2l->l}([mean f_geo, mean f_sem])`` over the ``N`` cell
  tokens, instead of the CA.
* ``"single-token"``: the authors' degenerate CA: one geo token ``ResMLP(W_b^emb b)`` and one sem
  token (the CNN map averaged over cells), so every softmax is 1, and no residual:
  ``f_fuse = (c_0 W_V^sem) * (g_0 W_V^geo)``.

Hand-written (about 9 K parameters) because no library ships this model; the blocks are torch's.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
import torch
from torch import nn

from ccisac_msgs_py import frames
from ccisac_msgs_py.types import CROP_SIZE_PX

#: Latent width l_vis (paper Table "Simulation Parameters").
L_VIS = 16
#: Cells per crop side of the CNN's output map: 64 px -> avg-pool 2 -> three stride-2 convs -> 4.
GRID_CELLS = 4
#: Channels of the four 3x3 convolutions (authors' code, docs/reference.md section 2: 3-8-16-16-16).
CNN_CHANNELS = (3, 8, 16, 16, 16)
#: Strides of those convolutions (a documented choice: 32 -> 16 -> 8 -> 4 -> 4 keeps the FLOPs near
#: the paper's Table 1, 290 K).
CNN_STRIDES = (2, 2, 2, 1)
#: Hidden width of the output MLP W^pro (authors' head 16-8-2).
HEAD_HIDDEN = 8
#: The variants (the full model and the ablations of Sec. VI-A).
VARIANTS = ("full", "nocrop", "concat", "single-token")


@dataclass(frozen=True)
class V2EDAConfig:
    """Hyper-parameters of :class:`V2EDA` (stored beside the shipped weights)."""

    variant: str = "full"
    l_vis: int = L_VIS
    grid_cells: int = GRID_CELLS

    def __post_init__(self) -> None:
        if self.variant not in VARIANTS:
            raise ValueError(f"V2EDAConfig.variant: expected one of {VARIANTS}, got {self.variant!r}")
        if self.l_vis < 1 or self.grid_cells < 1:
            raise ValueError(f"V2EDAConfig: l_vis and grid_cells must be >= 1, got {self.l_vis}, {self.grid_cells}")

    def to_dict(self) -> dict:
        return asdict(self)


class ResMLP(nn.Module):
    """Residual MLP block on the last axis: ``x + W2 ReLU(W1 x)``; shape ``(..., l)`` -> ``(..., l)``."""

    def __init__(self, width: int):
        super().__init__()
        self.fc1 = nn.Linear(width, width)
        self.fc2 = nn.Linear(width, width)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.fc2(torch.relu(self.fc1(x)))


class CropCNN(nn.Module):
    """The crop branch: avg-pool 2, four 3x3 conv + BN + ReLU (channels :data:`CNN_CHANNELS`).

    Input ``(B, 3, 64, 64)`` pixels in ``[0, 1]``; output the feature map ``(B, l_vis, G, G)``.
    """

    def __init__(self, l_vis: int = L_VIS):
        super().__init__()
        chans = list(CNN_CHANNELS[:-1]) + [l_vis]
        layers: list[nn.Module] = [nn.AvgPool2d(2)]
        for c_in, c_out, stride in zip(chans[:-1], chans[1:], CNN_STRIDES):
            conv = nn.Conv2d(c_in, c_out, 3, stride=stride, padding=1, bias=False)
            layers += [conv, nn.BatchNorm2d(c_out), nn.ReLU()]
        self.body = nn.Sequential(*layers)

    def forward(self, crop: torch.Tensor) -> torch.Tensor:
        return self.body(crop)


class CrossAttention(nn.Module):
    """One CA block of eqs. (23)-(24) read at one query: ``Softmax(q K^T / sqrt(l)) V``.

    ``q`` (B, 1, l), ``K`` (B, T, l), ``V`` (B, T, l) are already projected; returns the attended
    feature ``(B, l)`` and the attention weights ``(B, 1, T)`` (they sum to 1).
    """

    def __init__(self, l_vis: int):
        super().__init__()
        self.scale = 1.0 / math.sqrt(l_vis)

    def forward(self, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        attn = torch.softmax(torch.matmul(q, k.transpose(-1, -2)) * self.scale, dim=-1)
        return torch.matmul(attn, v)[:, 0], attn


def cell_offsets(grid_cells: int) -> torch.Tensor:
    """Centre offsets ``(u_j, v_j)`` of the ``G x G`` crop cells in units of the box size, ``(G^2, 2)``.

    Row-major over the CNN's map (cell ``j = row * G + col``); u along x (right), v along y (down).
    """
    c = (torch.arange(grid_cells, dtype=torch.float32) + 0.5) / grid_cells - 0.5
    v, u = torch.meshgrid(c, c, indexing="ij")
    return torch.stack([u.reshape(-1), v.reshape(-1)], dim=-1)


class V2EDA(nn.Module):
    """V2EDA of Alg. 1 (see the module docstring for the shapes and the variants).

    ``forward(box, crop)``: ``box`` (B, 4) normalised ``[x_c, y_c, w, h]``; ``crop`` (B, 3, 64, 64)
    float pixels in ``[0, 1]`` (ignored by ``"nocrop"``, may be ``None`` there). Returns the
    normalised angles ``(a, b)``, shape (B, 2), in ``[0, 1]``; :meth:`predict_angles` applies
    eqs. (26)-(27) to give radians.
    """

    def __init__(self, config: V2EDAConfig | None = None):
        super().__init__()
        self.config = config or V2EDAConfig()
        l = self.config.l_vis  # noqa: E741 - the paper's symbol
        self.box_embedding = nn.Linear(4, l)  # W_b^emb
        self.geo_mlp = ResMLP(l)
        variant = self.config.variant
        if variant != "nocrop":
            self.cnn = CropCNN(l)
            self.sem_mlp = ResMLP(l)
        if variant in ("full", "single-token"):
            self.w_q_geo = nn.Linear(l, l, bias=False)
            self.w_k_geo = nn.Linear(l, l, bias=False)
            self.w_v_geo = nn.Linear(l, l, bias=False)
            self.w_q_sem = nn.Linear(l, l, bias=False)
            self.w_v_sem = nn.Linear(l, l, bias=False)
            self.attention = CrossAttention(l)
        if variant == "concat":
            self.concat_fusion = nn.Linear(2 * l, l)
        self.head = nn.Sequential(nn.Linear(l, HEAD_HIDDEN), nn.ReLU(), nn.Linear(HEAD_HIDDEN, 2))  # W^pro
        self.register_buffer("offsets", cell_offsets(self.config.grid_cells), persistent=False)
        if variant in ("full", "concat"):
            self.cell_embedding = nn.Parameter(0.5 * torch.randn(self.config.grid_cells**2, l))  # E_j
        self.last_attention: tuple[torch.Tensor, torch.Tensor] | None = None

    # --- the two streams -------------------------------------------------------------------
    def cell_boxes(self, box: torch.Tensor) -> torch.Tensor:
        """Image footprints of the crop cells: (B, 4) -> (B, N, 4) ``[x_j, y_j, w/G, h/G]``."""
        wh = box[:, None, 2:4]
        centre = box[:, None, 0:2] + self.offsets[None] * wh
        return torch.cat([centre, (wh / self.config.grid_cells).expand_as(centre)], dim=-1)

    def geo_tokens(self, box: torch.Tensor) -> torch.Tensor:
        """f_geo: (B, N + 1, l) global + cell tokens for ``"full"``, (B, N, l) cell tokens for
        ``"concat"``, (B, 1, l) for the single-token forms."""
        if self.config.variant in ("nocrop", "single-token"):
            return self.geo_mlp(self.box_embedding(box))[:, None]  # g_0 alone
        cells = self.geo_mlp(self.box_embedding(self.cell_boxes(box)) + self.cell_embedding)  # g_1..N
        if self.config.variant == "concat":
            return cells
        return torch.cat([self.geo_mlp(self.box_embedding(box))[:, None], cells], dim=1)  # [g_0, g_1..N]

    def sem_tokens(self, crop: torch.Tensor) -> torch.Tensor:
        """f_sem: (B, N + 1, l) global + cell tokens for ``"full"``, (B, N, l) for ``"concat"``,
        (B, 1, l) for ``"single-token"``."""
        fmap = self.cnn(crop)  # (B, l, G, G)
        cells = fmap.flatten(2).transpose(1, 2)  # (B, N, l), cell j = row * G + col
        whole = cells.mean(dim=1, keepdim=True)  # c_0
        if self.config.variant == "single-token":
            tokens = whole
        elif self.config.variant == "full":
            tokens = torch.cat([whole, cells], dim=1)
        else:
            tokens = cells
        return self.sem_mlp(tokens)

    def fuse(self, f_geo: torch.Tensor, f_sem: torch.Tensor) -> torch.Tensor:
        """Eqs. (23)-(25) (or the concatenation ablation): (B, T, l) x 2 -> f_fuse (B, l)."""
        if self.config.variant == "concat":
            return self.concat_fusion(torch.cat([f_geo.mean(dim=1), f_sem.mean(dim=1)], dim=-1))
        g0, c0 = f_geo[:, :1], f_sem[:, :1]  # the global tokens: the queries that are read
        k = self.w_k_geo(f_geo)  # K1 = K2 = f_geo W_K^geo
        f1, attn1 = self.attention(self.w_q_geo(g0), k, self.w_v_sem(f_sem))  # eq. (23)
        f2, attn2 = self.attention(self.w_q_sem(c0), k, self.w_v_geo(f_geo))  # eq. (24)
        self.last_attention = (attn1.detach(), attn2.detach())
        if self.config.variant == "full":  # residual connections to the queries
            f1, f2 = f1 + g0[:, 0], f2 + c0[:, 0]
        return f1 * f2  # eq. (25)

    def forward(self, box: torch.Tensor, crop: torch.Tensor | None = None) -> torch.Tensor:
        tracing = torch.jit.is_tracing()
        if not tracing and (box.ndim != 2 or box.shape[1] != 4):
            raise ValueError(f"V2EDA box: expected shape (B, 4), got {tuple(box.shape)}")
        f_geo = self.geo_tokens(box)
        if self.config.variant == "nocrop":
            f_fuse = f_geo[:, 0]
        else:
            if not tracing and (
                crop is None or crop.ndim != 4 or tuple(crop.shape[1:]) != (3, CROP_SIZE_PX, CROP_SIZE_PX)
            ):
                shape = None if crop is None else tuple(crop.shape)
                raise ValueError(f"V2EDA crop: expected shape (B, 3, {CROP_SIZE_PX}, {CROP_SIZE_PX}), got {shape}")
            f_fuse = self.fuse(f_geo, self.sem_tokens(crop))
        return torch.sigmoid(self.head(f_fuse))

    @torch.inference_mode()
    def predict_angles(self, box, crop=None, window: frames.AngleWindow = frames.FOV_WINDOW):
        """Eqs. (26)-(27): numpy ``box`` (B, 4), ``crop`` (B, 64, 64, 3) uint8 -> ``(theta, phi)`` [rad], (B,)."""
        out = self(*as_tensors(box, crop)).numpy()
        return frames.denormalise_angles(out[:, 0], out[:, 1], window)


def crops_to_tensor(crops) -> torch.Tensor:
    """RGB uint8 crops ``(B, 64, 64, 3)`` (or one ``(64, 64, 3)``) -> float ``(B, 3, 64, 64)`` in [0, 1]."""
    arr = np.asarray(crops)
    if arr.ndim == 3:
        arr = arr[None]
    if arr.dtype != np.uint8 or arr.ndim != 4 or arr.shape[1:] != (CROP_SIZE_PX, CROP_SIZE_PX, 3):
        raise ValueError(
            f"crops: expected uint8 of shape (B, {CROP_SIZE_PX}, {CROP_SIZE_PX}, 3), got {arr.dtype} {arr.shape}"
        )
    return torch.from_numpy(np.ascontiguousarray(arr.transpose(0, 3, 1, 2))).float().div_(255.0)


def as_tensors(box, crop=None) -> tuple[torch.Tensor, torch.Tensor | None]:
    """numpy box ``(B, 4)`` or ``(4,)`` and uint8 crop(s) -> the tensors :meth:`V2EDA.forward` takes."""
    b = np.asarray(box, dtype=np.float32)
    if b.ndim == 1:
        b = b[None]
    if b.ndim != 2 or b.shape[1] != 4 or not np.all(np.isfinite(b)):
        raise ValueError(f"box: expected finite numbers of shape (B, 4), got {b.shape}")
    return torch.from_numpy(b), (None if crop is None else crops_to_tensor(crop))
