"""PointNet encoder with a classification head and a fully connected decoder (thesis Fig. 5-5).

Layout (widths at ``base_width`` b; thesis tuned model b = 32, original b = 64)::

    points (B, N, 3) -> [T-net(3)] -> shared b, b -> [T-net(b)] -> shared b, 2b, 16b
        -> global max pool (B, 16b) -> classifier 8b, 4b -> logits (B, n_classes)
                                    -> decoder 16b, 16b -> linear n_points*3 -> (B, n_points, 3)

Every layer is Linear -> BatchNorm -> activation, applied channels-last on ``(B * N, C)`` rows
(a shared 1x1 convolution). With T-nets on, the tuned configuration at 4,096 output points has
7,372,491 trainable parameters (7,378,821 counting batch-norm statistics), the thesis's
Appendix C figure.

In eval mode ``forward`` takes a fused path: batch norm folded into the linear layers, clouds
processed a few at a time so the widest ``(rows, 16b)`` block stays in cache, and the last
shared layer max-pooled before its bias and activation (valid because both activations are
monotonic). It matches the training-mode layer stack to float rounding (tests/test_model.py);
``python -m detector bench`` measures the whole detector's speed.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, fields
from typing import Any, Literal, cast

import numpy as np
import torch
from torch import Tensor, nn

from detector.constants import LABEL_MAP as LABEL_MAP  # re-exported
from detector.constants import SHAPES
from detector.validation import check_finite_fields, check_int

LABELS: tuple[str, ...] = SHAPES
"""Class names in label order (the thesis's alphabetical map: cone 0, cube 1, cylinder 2,
pyramid 3); the vocabulary's home is :mod:`detector.constants`."""

TNET_MULTIPLES: tuple[int, ...] = (1, 2, 16, 8, 4)
"""T-net widths as multiples of its input width k: shared k, 2k, 16k, then dense 8k, 4k
(thesis Ch. 6; the original PointNet's 64, 128, 1024, 512, 256 is k = 64)."""

Activation = Literal["relu", "tanh"]
_ACTIVATIONS = ("relu", "tanh")
_FUSED_ROWS = 8192
"""Points per block in the fused eval path (8,192 x 512 float32 = 16 MiB at base width 32)."""


def _multiples(value: Any, name: str, min_len: int) -> tuple[int, ...]:
    ok = isinstance(value, Sequence) and not isinstance(value, str) and len(value) >= min_len
    if ok:
        ok = all(
            isinstance(v, int | np.integer) and not isinstance(v, bool) and v >= 1 for v in value
        )
    if not ok:
        raise ValueError(
            f"PointNetConfig.{name} must be a tuple of at least {min_len} positive ints, "
            f"got {value!r}"
        )
    return tuple(int(v) for v in value)


@dataclass(frozen=True)
class PointNetConfig:
    """Architecture of :class:`PointNet`, validated on construction.

    Layer widths are multiples of ``base_width``; ``conv_widths`` etc. give them in channels.
    """

    n_points: int = 2048
    """Points in the decoder's reconstruction (the input may hold any number)."""
    base_width: int = 32
    """Width unit b; the thesis's tuned model uses 32, its original 64."""
    conv_multiples: tuple[int, ...] = (1, 1, 1, 2, 16)
    """Shared-layer widths / b: 32, 32, 32, 64, 512 at b = 32. The feature T-net (if any)
    follows the second layer, so it needs at least 3 layers."""
    use_tnet: bool = False
    """Add the input 3x3 T-net and the feature T-net after the second shared layer, both
    initialised to the identity transform."""
    tnet_reg: float = 0.001
    """Weight of the orthogonality penalty ``||I - A A^T||_F^2`` (batch mean, per T-net)."""
    classifier_multiples: tuple[int, ...] = (8, 4)
    """Classifier hidden widths / b: 256, 128 at b = 32 (thesis Appendix C; 512, 256 at b = 64).
    May be empty."""
    dropout: float = 0.3
    """Dropout after each classifier hidden layer."""
    decoder: bool = True
    """Build the reconstruction decoder; False gives the classifier-only model (Ch. 4, 5.1)."""
    decoder_multiples: tuple[int, ...] = (16, 16)
    """Decoder hidden widths / b: 512, 512 at b = 32 (Appendix C; 1024, 1024 at b = 64).
    A final linear layer maps to ``n_points * 3``. May be empty."""
    n_classes: int = 4
    batchnorm_momentum: float = 0.1
    """PyTorch convention: ``running = (1 - m) * running + m * batch``. Keras momentum k is
    m = 1 - k; the thesis's original model used Keras 0.0, i.e. m = 1.0."""
    activation: Activation = "relu"
    """Activation of every hidden layer: "relu" or "tanh"."""

    def __post_init__(self) -> None:
        check_finite_fields(self)
        for name in ("n_points", "base_width"):
            check_int("PointNetConfig", name, getattr(self, name), 1)
        if isinstance(self.n_classes, bool) or not isinstance(self.n_classes, int | np.integer):
            raise ValueError(
                f"PointNetConfig.n_classes must be an int >= 2, got {self.n_classes!r}"
            )
        if self.n_classes < 2:
            raise ValueError(
                f"PointNetConfig.n_classes must be an int >= 2, got {self.n_classes!r}"
            )
        for name in ("use_tnet", "decoder"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(
                    f"PointNetConfig.{name} must be True or False, got {getattr(self, name)!r}"
                )
        for name, min_len in (
            # The feature T-net sits after the second shared layer and needs one after it.
            ("conv_multiples", 3 if self.use_tnet else 1),
            ("classifier_multiples", 0),
            ("decoder_multiples", 0),
        ):
            object.__setattr__(self, name, _multiples(getattr(self, name), name, min_len))
        if not (isinstance(self.tnet_reg, int | float) and 0 <= self.tnet_reg < math.inf):
            raise ValueError(
                f"PointNetConfig.tnet_reg must be a finite float >= 0, got {self.tnet_reg!r}"
            )
        if not (isinstance(self.dropout, int | float) and 0 <= self.dropout < 1):
            raise ValueError(f"PointNetConfig.dropout must be in [0, 1), got {self.dropout!r}")
        m = self.batchnorm_momentum
        if isinstance(m, bool) or not (isinstance(m, int | float) and 0 < m <= 1):
            raise ValueError(f"PointNetConfig.batchnorm_momentum must be in (0, 1], got {m!r}")
        if self.activation not in _ACTIVATIONS:
            raise ValueError(
                f"PointNetConfig.activation must be one of {_ACTIVATIONS}, got {self.activation!r}"
            )

    @property
    def conv_widths(self) -> tuple[int, ...]:
        """Shared-layer output channels."""
        return tuple(m * self.base_width for m in self.conv_multiples)

    @property
    def classifier_widths(self) -> tuple[int, ...]:
        """Classifier hidden-layer widths."""
        return tuple(m * self.base_width for m in self.classifier_multiples)

    @property
    def decoder_widths(self) -> tuple[int, ...]:
        """Decoder hidden-layer widths (before the ``n_points * 3`` output layer)."""
        return tuple(m * self.base_width for m in self.decoder_multiples)

    @property
    def feature_dim(self) -> int:
        """Global feature width F (the last shared layer)."""
        return self.conv_widths[-1]

    def to_dict(self) -> dict[str, Any]:
        """Plain ``{field: value}`` (tuples kept), the inverse of ``PointNetConfig(**d)``."""
        return {f.name: getattr(self, f.name) for f in fields(self)}


@dataclass(frozen=True)
class PointNetOutput:
    """What :meth:`PointNet.forward` returns."""

    logits: Tensor
    """(B, n_classes) unnormalised class scores."""
    reconstruction: Tensor | None
    """(B, n_points, 3) decoded cloud in the input's (normalised) frame; None without decoder."""
    global_feature: Tensor
    """(B, F) max-pooled feature after the last shared layer's activation."""
    regularizer: Tensor
    """Scalar: ``tnet_reg`` times the summed T-net orthogonality penalties (0 without T-nets),
    ready to add to the loss."""


def _activate_(x: Tensor, activation: str) -> Tensor:
    return x.relu_() if activation == "relu" else x.tanh_()


class _Dense(nn.Module):
    """Linear -> BatchNorm1d -> activation on channels-last rows (R, C_in) -> (R, C_out)."""

    def __init__(self, c_in: int, c_out: int, momentum: float, activation: str) -> None:
        super().__init__()
        self.linear = nn.Linear(c_in, c_out)
        self.bn = nn.BatchNorm1d(c_out, momentum=momentum)
        self.activation = activation

    def forward(self, x: Tensor) -> Tensor:
        return _activate_(self.bn(self.linear(x)), self.activation)

    def fused(self) -> tuple[Tensor, Tensor]:
        """Weight (C_in, C_out) and bias (C_out,) of linear + eval-mode batch norm in one."""
        bn = self.bn
        assert bn.running_var is not None and bn.running_mean is not None  # tracked stats
        scale = bn.weight * torch.rsqrt(bn.running_var + bn.eps)
        weight = (self.linear.weight * scale[:, None]).t()
        bias = (self.linear.bias - bn.running_mean) * scale + bn.bias
        return weight, bias


def _stack(c_in: int, widths: Sequence[int], momentum: float, activation: str) -> nn.ModuleList:
    """Consecutive :class:`_Dense` layers ``c_in -> widths[0] -> ... -> widths[-1]``."""
    ins = (c_in, *widths)[: len(widths)]
    return nn.ModuleList(
        _Dense(i, o, momentum, activation) for i, o in zip(ins, widths, strict=True)
    )


Fused = list[tuple[Tensor, Tensor]]


def _fused_stack(layers: nn.ModuleList) -> Fused:
    """:meth:`_Dense.fused` of each layer of a :func:`_stack` (cached, :func:`cached_fused`)."""
    return cached_fused(layers, lambda: [cast(_Dense, m).fused() for m in layers])


def cached_fused(module: nn.Module, compute: Callable[[], Fused]) -> Fused:
    """``compute()``, the fused layers of ``module``, kept on the module and computed again
    only once one of its parameters or buffers was replaced, moved or changed in place (a
    training step, ``load_state_dict``): folding batch norm costs more than a small batch's
    pass through the fused layers."""
    tensors = [*module.parameters(), *module.buffers()]
    cached = module.__dict__.get("_fused_cache")
    fresh = (
        cached is not None
        and len(cached[0]) == len(tensors)
        and all(a is b and v == b._version for (a, v), b in zip(cached[0], tensors, strict=True))
    )
    if not fresh:
        # the tensors themselves are kept, so that none is freed and its memory reused
        cached = ([(t, t._version) for t in tensors], compute())
        module.__dict__["_fused_cache"] = cached
    assert cached is not None
    return cached[1]


def apply_fused(x: Tensor, layers: Fused, activation: str) -> Tensor:
    for weight, bias in layers:
        x = _activate_(torch.addmm(bias, x, weight), activation)
    return x


def shared_max_fused(x: Tensor, layers: Fused, activation: str) -> Tensor:
    """Fused shared layers on (c, N, C) then the max over points -> (c, C_out).

    The last layer's bias and activation come after the max: ``max act(h W + b)`` equals
    ``act(max(h W) + b)`` for a monotonic non-decreasing activation. Blocks of at most
    ``_FUSED_ROWS`` points keep the activations in cache: whole sets at a time when sets are
    small (patches: 4x faster than one pass over all of them), slices of points when one set
    is large.
    """
    c, n, c_in = x.shape
    if n < _FUSED_ROWS and c > 1:
        step = max(1, _FUSED_ROWS // n)
        blocks = [_shared_max_block(x[s : s + step], layers, activation) for s in range(0, c, step)]
        return torch.cat(blocks) if len(blocks) > 1 else blocks[0]
    return _shared_max_block(x, layers, activation)


def _shared_max_block(x: Tensor, layers: Fused, activation: str) -> Tensor:
    c, n, c_in = x.shape
    block = n if c > 1 else min(n, _FUSED_ROWS)
    (*hidden, (w_last, b_last)) = layers
    pooled: Tensor | None = None
    for start in range(0, n, block):
        h = x[:, start : start + block].reshape(-1, c_in)
        h = apply_fused(h, hidden, activation)
        m = torch.mm(h, w_last).view(c, -1, w_last.shape[1]).amax(1)
        pooled = m if pooled is None else torch.maximum(pooled, m)
    assert pooled is not None
    return _activate_(pooled + b_last, activation)


def _orthogonality(t: Tensor) -> Tensor:
    """Summed ``||I - A A^T||_F^2`` over the batch of (B, k, k) transforms."""
    eye = torch.eye(t.shape[-1], dtype=t.dtype, device=t.device)
    return (torch.bmm(t, t.transpose(1, 2)) - eye).square().sum()


class TNet(nn.Module):
    """Predicts a (k, k) transform from a (B, N, k) cloud; the identity at initialisation."""

    def __init__(self, k: int, momentum: float, activation: str) -> None:
        super().__init__()
        self.k = k
        widths = [m * k for m in TNET_MULTIPLES]
        shared_w, head_w = widths[:3], widths[3:]
        self.shared = _stack(k, shared_w, momentum, activation)
        self.head = _stack(shared_w[-1], head_w, momentum, activation)
        self.out = nn.Linear(head_w[-1], k * k)
        nn.init.zeros_(self.out.weight)
        with torch.no_grad():
            self.out.bias.copy_(torch.eye(k).flatten())

    def forward(self, x: Tensor) -> Tensor:
        """(B, N, k) -> (B, k, k), training-style layer stack."""
        b, n, k = x.shape
        h = x.reshape(b * n, k)
        for layer in self.shared:
            h = layer(h)
        h = h.view(b, n, -1).amax(1)
        for layer in self.head:
            h = layer(h)
        return self.out(h).view(b, k, k)

    def fused_params(self) -> tuple[Fused, Fused]:
        return _fused_stack(self.shared), _fused_stack(self.head)

    def forward_fused(self, x: Tensor, params: tuple[Fused, Fused], activation: str) -> Tensor:
        shared, head = params
        g = apply_fused(shared_max_fused(x, shared, activation), head, activation)
        return torch.addmm(self.out.bias, g, self.out.weight.t()).view(-1, self.k, self.k)


class PointNet(nn.Module):
    """PointNet classifier with an optional fully connected reconstruction decoder.

    Parameters
    ----------
    config : PointNetConfig
        Architecture; kept as ``self.config``.

    Notes
    -----
    Input clouds should be normalised (:func:`normalize_cloud`): the thesis trains on
    unit-size clouds and the reconstruction comes out in the same frame. Training mode needs
    a batch of at least 2 clouds (batch norm on the dense layers).
    """

    def __init__(self, config: PointNetConfig | None = None) -> None:
        super().__init__()
        self.config = cfg = config if config is not None else PointNetConfig()
        mom, act = cfg.batchnorm_momentum, cfg.activation
        widths = cfg.conv_widths
        self.input_tnet = TNet(3, mom, act) if cfg.use_tnet else None
        self.convs = _stack(3, widths, mom, act)
        self.feature_tnet = TNet(widths[1], mom, act) if cfg.use_tnet else None
        cls_w = cfg.classifier_widths
        self.classifier = _stack(widths[-1], cls_w, mom, act)
        self.dropout = nn.Dropout(cfg.dropout)
        self.logits = nn.Linear(cls_w[-1] if cls_w else widths[-1], cfg.n_classes)
        if cfg.decoder:
            dec_w = cfg.decoder_widths
            self.decoder: nn.ModuleList | None = _stack(widths[-1], dec_w, mom, act)
            width = dec_w[-1] if dec_w else widths[-1]
            self.reconstruction: nn.Linear | None = nn.Linear(width, cfg.n_points * 3)
        else:
            self.decoder = None
            self.reconstruction = None

    def count_parameters(self, include_bn_statistics: bool = False) -> int:
        """Number of trainable parameters; with ``include_bn_statistics`` also the batch-norm
        running means and variances (Keras's "Total params")."""
        n = sum(p.numel() for p in self.parameters())
        if include_bn_statistics:
            for m in self.modules():
                if isinstance(m, nn.BatchNorm1d):
                    assert m.running_mean is not None and m.running_var is not None  # tracked
                    n += m.running_mean.numel() + m.running_var.numel()
        return n

    def _check_input(self, points: Tensor) -> Tensor:
        if not isinstance(points, Tensor) or points.ndim != 3 or points.shape[-1] != 3:
            shape = tuple(points.shape) if isinstance(points, Tensor) else type(points).__name__
            raise ValueError(f"points must be a (B, N, 3) tensor, got {shape}")
        if points.shape[0] < 1 or points.shape[1] < 1:
            raise ValueError(f"points needs B >= 1 and N >= 1, got {tuple(points.shape)}")
        if not points.is_floating_point():
            raise ValueError(f"points must be floating point, got {points.dtype}")
        w = self.logits.weight
        return points.to(dtype=w.dtype, device=w.device)

    def forward(self, points: Tensor) -> PointNetOutput:
        """Classify (and reconstruct) a batch of clouds.

        Parameters
        ----------
        points : Tensor
            (B, N, 3) clouds, any N >= 1; cast to the model's dtype and device.

        Returns
        -------
        PointNetOutput
            ``logits`` (B, n_classes), ``reconstruction`` (B, n_points, 3) or None,
            ``global_feature`` (B, F), scalar ``regularizer``.
        """
        points = self._check_input(points)
        if self.training:
            return self._forward_reference(points)
        return self._forward_fused(points)

    @torch.inference_mode()
    def predict(self, points: Tensor | np.ndarray) -> PointNetOutput:
        """Eval-mode inference without autograd; restores the previous train/eval mode.

        Parameters
        ----------
        points : Tensor or ndarray
            (B, N, 3) or a single (N, 3) cloud (returned as a batch of one).
        """
        w = self.logits.weight
        x = torch.as_tensor(points, dtype=w.dtype, device=w.device)
        if x.ndim == 2:
            x = x.unsqueeze(0)
        was_training = self.training
        self.eval()
        try:
            return self(x)
        finally:
            self.train(was_training)

    def _forward_reference(self, points: Tensor) -> PointNetOutput:
        """The plain layer stack (batch statistics in training mode)."""
        cfg = self.config
        b, n, _ = points.shape
        reg = points.new_zeros(())
        x = points
        if self.input_tnet is not None:
            t = self.input_tnet(x)
            x = torch.bmm(x, t)
            reg = reg + _orthogonality(t)
        h = x.reshape(b * n, 3)
        for layer in self.convs[:2]:
            h = layer(h)
        if self.feature_tnet is not None:
            feat = h.view(b, n, -1)
            t = self.feature_tnet(feat)
            h = torch.bmm(feat, t).reshape(b * n, -1)
            reg = reg + _orthogonality(t)
        for layer in self.convs[2:]:
            h = layer(h)
        g = h.view(b, n, -1).amax(1)

        c = g
        for layer in self.classifier:
            c = self.dropout(layer(c))
        logits = self.logits(c)
        rec = None
        if self.decoder is not None and self.reconstruction is not None:
            d = g
            for layer in self.decoder:
                d = layer(d)
            rec = self.reconstruction(d).view(b, cfg.n_points, 3)
        return PointNetOutput(logits, rec, g, reg * (cfg.tnet_reg / b))

    def _forward_fused(self, points: Tensor) -> PointNetOutput:
        """Eval-mode path: folded batch norm, cache-sized blocks, pool before the last bias."""
        cfg = self.config
        act = cfg.activation
        b, n, _ = points.shape
        convs = _fused_stack(self.convs)
        tin = self.input_tnet.fused_params() if self.input_tnet is not None else None
        tfeat = self.feature_tnet.fused_params() if self.feature_tnet is not None else None
        reg = points.new_zeros(())
        step = max(1, _FUSED_ROWS // n)
        pooled = []
        for start in range(0, b, step):
            x = points[start : start + step]
            if self.input_tnet is not None and tin is not None:
                t = self.input_tnet.forward_fused(x, tin, act)
                x = torch.bmm(x, t)
                reg = reg + _orthogonality(t)
            if self.feature_tnet is not None and tfeat is not None:
                c = x.shape[0]
                h = apply_fused(x.reshape(c * n, 3), convs[:2], act).view(c, n, -1)
                t = self.feature_tnet.forward_fused(h, tfeat, act)
                h = torch.bmm(h, t)
                reg = reg + _orthogonality(t)
                pooled.append(shared_max_fused(h, convs[2:], act))
            else:
                pooled.append(shared_max_fused(x, convs, act))
        g = pooled[0] if len(pooled) == 1 else torch.cat(pooled)

        hidden = apply_fused(g, _fused_stack(self.classifier), act)
        logits = torch.addmm(self.logits.bias, hidden, self.logits.weight.t())
        rec = None
        if self.decoder is not None and self.reconstruction is not None:
            d = apply_fused(g, _fused_stack(self.decoder), act)
            out = self.reconstruction
            rec = torch.addmm(out.bias, d, out.weight.t()).view(b, cfg.n_points, 3)
        return PointNetOutput(logits, rec, g, reg * (cfg.tnet_reg / b))


def normalize_cloud(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Centre a cloud on its centroid and scale it so its farthest point has norm 1.

    Parameters
    ----------
    points : ndarray
        (N, 3) points, any units (metres), N >= 1, finite, not all equal.

    Returns
    -------
    normalized : ndarray
        (N, 3) float32, ``(points - center) / scale``.
    center : ndarray
        (3,) float64 centroid, in the input's units.
    scale : float
        Largest distance from the centroid, in the input's units; invert with
        ``normalized * scale + center``.
    """
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] < 1:
        raise ValueError(f"points must be an (N, 3) array with N >= 1, got shape {p.shape}")
    if not np.isfinite(p).all():
        raise ValueError("points must be finite (no NaN or inf)")
    center = p.mean(0)
    q = p - center
    scale = float(np.sqrt(np.max(np.einsum("ij,ij->i", q, q))))
    if not scale > 0:
        raise ValueError("cannot normalise a cloud whose points all coincide (scale 0)")
    return (q / scale).astype(np.float32), center, scale


def normalize_clouds(points: Tensor, mask: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor]:
    """Batched :func:`normalize_cloud`: centroid to the origin, farthest point to norm 1.

    Parameters
    ----------
    points : Tensor
        (B, N, 3) float clouds.
    mask : Tensor, optional
        (B, N) bool, True for valid points; padding is ignored and comes out as zeros.

    Returns
    -------
    normalized : Tensor
        (B, N, 3), same dtype.
    center : Tensor
        (B, 3) centroids.
    scale : Tensor
        (B,) largest centroid distances (> 0; a degenerate cloud raises ValueError).
    """
    if not isinstance(points, Tensor) or points.ndim != 3 or points.shape[-1] != 3:
        shape = tuple(points.shape) if isinstance(points, Tensor) else type(points).__name__
        raise ValueError(f"points must be a (B, N, 3) tensor, got {shape}")
    if mask is None:
        center = points.mean(1)
        q = points - center[:, None]
        scale = torch.linalg.vector_norm(q, dim=-1).amax(1)
    else:
        if mask.shape != points.shape[:2] or mask.dtype != torch.bool:
            raise ValueError(f"mask must be a bool tensor of shape {tuple(points.shape[:2])}")
        w = mask.unsqueeze(-1).to(points.dtype)
        center = (points * w).sum(1) / mask.sum(1, keepdim=True).clamp_min(1).to(points.dtype)
        q = (points - center[:, None]) * w
        scale = torch.linalg.vector_norm(q, dim=-1).amax(1)
    if not bool((scale > 0).all()):
        raise ValueError("cannot normalise a cloud whose (valid) points all coincide (scale 0)")
    return q / scale[:, None, None], center, scale
