"""Attention building blocks: relative 3D rotary position encoding, FiLM-controlled relative attention layers
and the plain language attention (the layers of 3D Diffuser Actor, with MetaDP's control signal).

Shapes: ``B`` batch, ``N``/``M`` tokens, ``F`` width, ``h`` heads, ``d = F / h``.

Rotary code (3D Diffuser Actor's ``RotaryPositionEncoding3D``): ``F/3`` channels per axis laid out
``[x | y | z]``; in each block channel pair ``k`` turns by ``p_axis · ω_k`` with ``ω_k = 10000^(−2k/(F/3))``.
It is applied to the projected queries and keys **before** the head split (so one pair can straddle a head
boundary when ``d`` is odd, as in the original). Since rotations compose, ``q_i · k_j`` depends on the
positions only through ``p_i − p_j`` (MetaDP Eq. 3). Values are not rotated.

FiLM (MetaDP Eq. 4): a layer with control takes ``film = (γ, β)`` of shape ``(B, 2F)`` and computes its
queries from ``x + γ·x + β``; keys and values come from the unmodulated tokens, so they do not depend on the
denoising step and can be cached across steps (:meth:`RotaryAttention.project_kv`).
"""

from __future__ import annotations

import functools
import math

import torch
import torch.nn.functional as F
from torch import nn

__all__ = [
    "KV",
    "FeedForward",
    "LanguageAttentionLayer",
    "RelativeAttentionLayer",
    "Rope",
    "RotaryAttention",
    "RotaryPositionEncoding3D",
    "apply_rotary",
    "modulate",
    "pack_index",
    "pack_rope",
    "padded_head_dim",
    "sinusoidal_embedding",
]

Rope = tuple[torch.Tensor, torch.Tensor]
"""Rotary code ``(cos, sin)``, each ``(B, N, F)``, or ``(B, N, P)`` in the packed head layout of
:class:`RotaryAttention` (:func:`pack_rope`)."""

KV = tuple[torch.Tensor, torch.Tensor]
"""Projected keys (rotated) and values in head layout, each ``(B, h, M, d')``: ``d' = padded_head_dim(d)``,
the channels past ``d`` are zero."""


def padded_head_dim(head_dim: int) -> int:
    """``d`` rounded up to a multiple of 8. Attention runs on heads zero-padded to it: the scores and the
    outputs are those of ``d`` channels (the padding adds exact zeros; the softmax scale stays
    ``1/sqrt(d)``), and the CPU attention kernel is about 1.7x faster at 16 channels than at 15 (the paper's
    width 120 / 8 heads)."""
    return -(-head_dim // 8) * 8


class RotaryPositionEncoding3D(nn.Module):
    """xyz ``(B, N, 3)`` → rotary code ``(cos, sin)`` each ``(B, N, F)``; ``F`` must be a multiple of 6."""

    def __init__(self, width: int) -> None:
        super().__init__()
        if width % 6 != 0:
            raise ValueError(f"width: the 3D rotary code needs a multiple of 6, got {width}")
        per_axis = width // 3
        k = torch.arange(per_axis // 2, dtype=torch.float32)
        freqs = torch.exp(k * (-2.0 * math.log(10000.0) / per_axis))
        self.register_buffer("freqs", freqs, persistent=False)
        self.width = width

    def forward(self, xyz: torch.Tensor) -> Rope:
        if xyz.shape[-1] != 3:
            raise ValueError(f"xyz: expected (..., 3), got {tuple(xyz.shape)}")
        with torch.no_grad():
            freqs: torch.Tensor = self.freqs  # type: ignore[assignment]
            angles = xyz.float()[..., :, None] * freqs  # (..., 3, F/6)
            angles = angles.repeat_interleave(2, dim=-1).flatten(-2)  # (..., F): [x | y | z], pairs repeated
            return angles.cos().to(xyz.dtype), angles.sin().to(xyz.dtype)


def apply_rotary(x: torch.Tensor, rope: Rope) -> torch.Tensor:
    """Rotate channel pairs of ``x (B, N, F)``: ``(a, b) → (a·cos − b·sin, b·cos + a·sin)``."""
    cos, sin = rope
    pairs = x.reshape(*x.shape[:-1], -1, 2)
    rotated = torch.stack([-pairs[..., 1], pairs[..., 0]], dim=-1).flatten(-2)
    return x * cos + rotated * sin


def modulate(x: torch.Tensor, film: torch.Tensor | None) -> torch.Tensor:
    """``x + γ·x + β`` for ``x (B, N, F)``, ``film (B, 2F)`` = ``[γ | β]``; identity if ``film`` is None."""
    if film is None:
        return x
    gamma, beta = film.chunk(2, dim=-1)
    return torch.addcmul(beta[:, None], x, 1 + gamma[:, None])


def sinusoidal_embedding(t: torch.Tensor, dim: int) -> torch.Tensor:
    """3D Diffuser Actor's ``SinusoidalPosEmb``: ``t (B,)`` → ``(B, dim)`` = ``[sin | cos]``."""
    half = dim // 2
    scale = math.log(10000) / (half - 1)
    freqs = torch.exp(torch.arange(half, device=t.device, dtype=torch.float32) * -scale)
    arg = t.float()[:, None] * freqs[None]
    return torch.cat([arg.sin(), arg.cos()], dim=-1)


class RotaryAttention(nn.Module):
    """Multi-head attention whose queries and keys carry the rotary code (when given).

    The keys/values of a token set can be projected once (:meth:`project_kv`) and reused.

    Layout: attention runs on heads zero-padded from ``d`` to ``d' = padded_head_dim(d)`` channels, i.e. on
    ``P = h·d'`` packed channels (channel ``c`` of the width-``F`` layout sits at ``(c // d)·d' + c % d``).
    The projections write that layout directly (their weights are the module's, with zero rows for the
    padding), and the rotary code is applied in it: the pairwise rotation is a fixed signed permutation of
    the projected channels, so its rotated half ``x·R`` comes out of the same matrix product (weight rows
    permuted and negated) and the rotation is ``a·cos + b·sin`` with no reshuffling of activations. The
    output projection reads the packed layout (zero columns for the padding). Same values as projecting,
    rotating, padding, attending and slicing, up to float rounding. The packed weights are rebuilt on
    every call while autograd records, and cached (against the parameters' versions) when it does not.
    """

    def __init__(self, width: int, heads: int, dropout: float = 0.0) -> None:
        super().__init__()
        if width % heads != 0:
            raise ValueError(f"width: {width} is not a multiple of heads ({heads})")
        self.width, self.heads, self.dropout = width, heads, dropout
        self.head_dim = width // heads
        self.padded_dim = padded_head_dim(self.head_dim)
        self.packed = heads * self.padded_dim
        self.q_proj = nn.Linear(width, width)
        self.kv_proj = nn.Linear(width, 2 * width)
        self.out_proj = nn.Linear(width, width)
        for lin in (self.q_proj, self.kv_proj):
            nn.init.xavier_uniform_(lin.weight)
            nn.init.zeros_(lin.bias)
        nn.init.zeros_(self.out_proj.bias)
        c = torch.arange(width)
        self.register_buffer("pack_index", pack_index(width, heads), persistent=False)
        self.register_buffer("pair_index", c ^ 1, persistent=False)
        self.register_buffer("pair_sign", torch.where(c % 2 == 0, -1.0, 1.0), persistent=False)
        self._cache: dict[str, tuple[tuple[int, ...], torch.Tensor, torch.Tensor]] = {}

    # ---- packed weights --------------------------------------------------------------------------------

    def _pack_rows(
        self, w: torch.Tensor, b: torch.Tensor, rotated: bool
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Rows ``(F, F_in)`` / ``(F,)`` of a projection → the packed ``(P, F_in)`` / ``(P,)``; ``rotated``:
        the rows of ``x·R`` (the pair partner's row, negated on even channels)."""
        if rotated:
            sign: torch.Tensor = self.pair_sign  # type: ignore[assignment]
            pair: torch.Tensor = self.pair_index  # type: ignore[assignment]
            w = w.index_select(0, pair) * sign.to(w.dtype)[:, None]
            b = b.index_select(0, pair) * sign.to(b.dtype)
        if self.packed == self.width:
            return w, b
        idx: torch.Tensor = self.pack_index  # type: ignore[assignment]
        wp = w.new_zeros(self.packed, w.shape[1]).index_copy(0, idx, w)
        return wp, b.new_zeros(self.packed).index_copy(0, idx, b)

    def _weights(self, kind: str) -> tuple[torch.Tensor, torch.Tensor]:
        """Packed weight and bias of ``kind``: ``q`` ``(P, F)``, ``qr`` (with the rotated half, ``(2P, F)``),
        ``kv`` ``(2P, F)``, ``kvr`` (keys, rotated keys, values: ``(3P, F)``) or ``out`` ``(F, P)``."""
        params = (self.q_proj, self.kv_proj, self.out_proj)
        record = torch.is_grad_enabled() and any(p.requires_grad for m in params for p in m.parameters())
        key: tuple[int, ...] = ()
        if not record:
            key = tuple(v for m in params for p in (m.weight, m.bias) for v in (p.data_ptr(), p._version))
            hit = self._cache.get(kind)
            if hit is not None and hit[0] == key:
                return hit[1], hit[2]
        w, b = self._build(kind)
        if not record:
            self._cache[kind] = (key, w, b)
        return w, b

    def _build(self, kind: str) -> tuple[torch.Tensor, torch.Tensor]:
        f = self.width
        if kind == "out":
            w = self.out_proj.weight
            if self.packed != f:
                idx: torch.Tensor = self.pack_index  # type: ignore[assignment]
                w = w.new_zeros(f, self.packed).index_copy(1, idx, w)
            return w, self.out_proj.bias
        if kind in ("q", "qr"):
            src_w, src_b = self.q_proj.weight, self.q_proj.bias
            parts = [self._pack_rows(src_w, src_b, False)]
            if kind == "qr":
                parts.append(self._pack_rows(src_w, src_b, True))
        else:
            kw, vw = self.kv_proj.weight[:f], self.kv_proj.weight[f:]
            kb, vb = self.kv_proj.bias[:f], self.kv_proj.bias[f:]
            parts = [self._pack_rows(kw, kb, False)]
            if kind == "kvr":
                parts.append(self._pack_rows(kw, kb, True))
            parts.append(self._pack_rows(vw, vb, False))
        return torch.cat([p[0] for p in parts]), torch.cat([p[1] for p in parts])

    # ---- attention ------------------------------------------------------------------------------------

    def packed_rope(self, rope: Rope) -> Rope:
        """A rotary code in the width layout ``(B, N, F)`` → the packed layout ``(B, N, P)`` (a code
        already packed is returned as is). Pack once and reuse it: every layer of one width and head
        count shares the layout."""
        return pack_rope(rope, self.width, self.heads)

    def _rotate(self, x: torch.Tensor, rope: Rope) -> torch.Tensor:
        """``x (B, N, 2P) = [a | a·R]`` → ``a·cos + (a·R)·sin`` ``(B, N, P)``."""
        cos, sin = self.packed_rope(rope)
        p = self.packed
        return torch.addcmul(x[..., :p] * cos, x[..., p : 2 * p], sin)

    def _heads(self, x: torch.Tensor) -> torch.Tensor:
        """``(B, N, P)`` (any strides with a unit last stride) → ``(B, h, N, d')`` (a view)."""
        return x.view(*x.shape[:-1], self.heads, self.padded_dim).transpose(1, 2)

    def project_kv(self, value: torch.Tensor, rope: Rope | None) -> KV:
        """Keys (rotated) and values of ``value (B, M, F)`` in head layout; ``rope`` in either layout."""
        p = self.packed
        if rope is None:
            w, b = self._weights("kv")
            kv = F.linear(value, w, b)
            return self._heads(kv[..., :p]), self._heads(kv[..., p:])
        w, b = self._weights("kvr")
        kv = F.linear(value, w, b)
        return self._heads(self._rotate(kv, rope)), self._heads(kv[..., 2 * p :])

    def forward(
        self,
        query: torch.Tensor,
        kv: KV,
        query_rope: Rope | None,
        key_mask: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Attend ``query (B, N, F)`` to ``kv``; ``key_mask (B, M)``, True attends. → ``(B, N, F)``."""
        if query_rope is None:
            w, b = self._weights("q")
            q = F.linear(query, w, b)
        else:
            w, b = self._weights("qr")
            q = self._rotate(F.linear(query, w, b), query_rope)
        mask = None if key_mask is None else key_mask[:, None, None, :]
        drop = self.dropout if self.training else 0.0
        out = F.scaled_dot_product_attention(
            self._heads(q), kv[0], kv[1], attn_mask=mask, dropout_p=drop, scale=self.head_dim**-0.5
        )
        wo, bo = self._weights("out")
        result: torch.Tensor = F.linear(out.transpose(1, 2).flatten(-2), wo, bo)
        return result


def pack_index(width: int, heads: int) -> torch.Tensor:
    """``(F,)`` int64 (CPU): where channel ``c`` of the width layout sits in the packed head layout,
    ``(c // d)·d' + c % d`` (see :class:`RotaryAttention`)."""
    return _pack_index(width, heads).clone()


@functools.cache
def _pack_index(width: int, heads: int) -> torch.Tensor:
    with torch.inference_mode(False):  # a normal tensor, whichever mode the first call runs in
        d = width // heads
        c = torch.arange(width)
        return (c // d) * padded_head_dim(d) + c % d


def pack_rope(rope: Rope, width: int, heads: int) -> Rope:
    """Rotary code ``(B, N, F)`` → packed ``(B, N, P)`` with zeros in the padding channels (those of the
    projections are zero too); a code whose last dimension is already ``P`` is returned as is."""
    p = heads * padded_head_dim(width // heads)
    cos, sin = rope
    if cos.shape[-1] == p:
        return rope
    if cos.shape[-1] != width:
        raise ValueError(f"rope: expected a last dimension of {width} or {p}, got {tuple(cos.shape)}")
    idx = _pack_index(width, heads).to(cos.device)
    shape = (*cos.shape[:-1], p)
    return (
        cos.new_zeros(shape).index_copy(-1, idx, cos),
        sin.new_zeros(shape).index_copy(-1, idx, sin),
    )


class RelativeAttentionLayer(nn.Module):
    """Relative (rotary) cross- or self-attention with post-LayerNorm and FiLM on the query side.

    ``out = LN(query + Attn(modulate(query, film), value))``. Self-attention is ``value = query``.
    """

    def __init__(self, width: int, heads: int) -> None:
        super().__init__()
        self.attn = RotaryAttention(width, heads)
        self.norm = nn.LayerNorm(width)

    def forward(
        self,
        query: torch.Tensor,
        kv: KV,
        query_rope: Rope | None,
        film: torch.Tensor | None = None,
        key_mask: torch.Tensor | None = None,
    ) -> torch.Tensor:
        out = self.attn(modulate(query, film), kv, query_rope, key_mask)
        result: torch.Tensor = self.norm(query + out)
        return result


class FeedForward(nn.Module):
    """3D Diffuser Actor's ``FeedforwardLayer``: ``x' = modulate(x); LN(x' + W2 ReLU(W1 x'))``, hidden = F."""

    def __init__(self, width: int, hidden: int | None = None) -> None:
        super().__init__()
        hidden = hidden or width
        self.linear1 = nn.Linear(width, hidden)
        self.linear2 = nn.Linear(hidden, width)
        self.norm = nn.LayerNorm(width)
        for lin in (self.linear1, self.linear2):
            nn.init.xavier_uniform_(lin.weight)

    def forward(self, x: torch.Tensor, film: torch.Tensor | None = None) -> torch.Tensor:
        x = modulate(x, film)
        result: torch.Tensor = self.norm(x + self.linear2(F.relu(self.linear1(x))))
        return result


class LanguageAttentionLayer(nn.Module):
    """Plain cross-attention to language tokens (no rotary code, no FiLM), DETR-style post-norm.

    ``x = LN(x + drop(Attn(x + sem_pos, lang)))`` then, with ``ffn``, ``x = LN(x + drop(FFN_4F(x)))``.
    """

    def __init__(self, width: int, heads: int, dropout: float, ffn: bool) -> None:
        super().__init__()
        self.attn = RotaryAttention(width, heads, dropout=dropout)
        self.norm1 = nn.LayerNorm(width)
        self.drop = nn.Dropout(dropout)
        self.ffn: nn.Sequential | None = None
        if ffn:
            self.ffn = nn.Sequential(
                nn.Linear(width, 4 * width), nn.ReLU(), nn.Dropout(dropout), nn.Linear(4 * width, width)
            )
            self.norm2 = nn.LayerNorm(width)

    def forward(
        self, x: torch.Tensor, kv: KV, lang_mask: torch.Tensor | None, sem_pos: torch.Tensor | None = None
    ) -> torch.Tensor:
        q = x if sem_pos is None else x + sem_pos
        x = self.norm1(x + self.drop(self.attn(q, kv, None, lang_mask)))
        if self.ffn is not None:
            x = self.norm2(x + self.drop(self.ffn(x)))
        return x
