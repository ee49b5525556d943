"""The MetaDP network: scene/language encoding, current-EE token, control module and denoising head.

Data flow (``B`` batch, ``N`` scene tokens, ``K = max(N // fps_factor, 1)``, ``F`` width, ``L`` language
tokens):

1. :meth:`MetaDPModel.encode` (once per observation): backbone + FPN → scene tokens ``(B, N, F)`` at xyz
   ``(B, N, 3)`` (workspace-normalised); ``vl_layers`` × scene→language cross-attention; the current-EE token
   (a learnable ``F``-vector placed at the current gripper xyz) cross-attends to the full scene
   (``ee_layers``); FPS keeps ``K`` scene tokens. → :class:`SceneContext`.
2. :meth:`MetaDPModel.head` (once per denoising step): noisy ``[pos(3), rot6D(6)]`` → Linear → language
   attention → fusion with the EE token (MLP on ``[traj; ee]``, or ``traj +`` that MLP: ``ee_fusion``) →
   ``cross_layers`` × cross-attention to all ``N`` tokens → ``self_layers`` × self-attention over
   ``[traj; K FPS tokens]`` → separate rotation and position branches (``branch_layers`` each) →
   ``ε_rot (6)``, ``ε_pos (3)`` and the openness logit (from the position branch).
   Output ``(B, 10) = [ε_pos, ε_rot, open_logit]``.
3. :class:`ControlModule`: ``γ, β = P_t(SiLU(MLP(sin(t)))) + P_m(SiLU(m))`` per FiLM site, zero-initialised;
   every head attention (and, with ``film_ffn``, every head FFN input) is modulated by it (Eq. 4).

Caching (:meth:`MetaDPModel.prepare_cache`): the keys/values (with rotary codes) of the ``N`` scene tokens
in each cross-attention layer, of the language tokens, and of the FPS tokens in the first self-attention
layer do not depend on ``t``; neither does the meta vector's FiLM part. The last layer of each branch only
computes the keypose token (the FPS token outputs of that layer are never used). ``naive=True`` disables all
of this, for reference and benchmarks; the results are the same up to float rounding.
"""

from __future__ import annotations

import dataclasses
from typing import Literal, cast

import torch
import torch.nn.functional as F
from torch import nn

from metadp_deploy.policy.attention import (
    KV,
    FeedForward,
    LanguageAttentionLayer,
    RelativeAttentionLayer,
    Rope,
    RotaryPositionEncoding3D,
    pack_rope,
    sinusoidal_embedding,
)
from metadp_deploy.policy.backbones import build_backbone
from metadp_deploy.policy.config import ModelConfig
from metadp_deploy.policy.encoder import SceneEncoder
from metadp_deploy.policy.fps import farthest_point_sample

__all__ = ["ControlModule", "FiLMBlock", "MetaDPModel", "SceneContext"]


def _blocks(modules: nn.ModuleList) -> list[FiLMBlock]:
    return [cast(FiLMBlock, m) for m in modules]


def _cat_rope(a: Rope, b: Rope) -> Rope:
    return torch.cat([a[0], b[0]], dim=1), torch.cat([a[1], b[1]], dim=1)


@dataclasses.dataclass
class SceneContext:
    """Everything the denoising head needs from one observation batch (all on the model's device).

    Attributes:
        feats / pos / rope / mask: scene tokens ``(B, N, F)``, xyz ``(B, N, 3)``, rotary code (packed head
            layout, ``(B, N, P)`` each), validity ``(B, N)`` (None: all valid).
        fps_feats / fps_rope / fps_mask: the ``K`` sampled tokens, their rotary code and validity.
        lang / lang_mask: projected language tokens ``(B, L, F)`` and mask (None: no padding).
        ee: the current-EE token ``(B, 1, F)``, or None without it.
        cross_kv / lang_kv / self0_kv: step-independent keys/values (:meth:`MetaDPModel.prepare_cache`).
    """

    feats: torch.Tensor
    pos: torch.Tensor
    rope: Rope
    mask: torch.Tensor | None
    fps_feats: torch.Tensor
    fps_rope: Rope
    fps_mask: torch.Tensor | None
    lang: torch.Tensor
    lang_mask: torch.Tensor | None
    ee: torch.Tensor | None
    cross_kv: list[KV] | None = None
    lang_kv: KV | None = None
    self0_kv: KV | None = None

    @property
    def cached(self) -> bool:
        return self.lang_kv is not None

    def expand(self, k: int) -> SceneContext:
        """The context of a one-observation batch repeated ``k`` times along the batch (views, no copies):
        ``k`` denoising chains of the same observation, e.g. for a consensus of samples.

        Raises:
            ValueError: the batch is not 1, or ``k < 1``.
        """
        if k < 1:
            raise ValueError(f"k: expected >= 1, got {k}")
        if self.feats.shape[0] != 1:
            raise ValueError(f"expand: needs a batch of one observation, got {self.feats.shape[0]}")

        def rep(t: torch.Tensor) -> torch.Tensor:
            return t.expand(k, *t.shape[1:])

        def opt(t: torch.Tensor | None) -> torch.Tensor | None:
            return None if t is None else rep(t)

        def pair(p: tuple[torch.Tensor, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
            return rep(p[0]), rep(p[1])

        return SceneContext(
            feats=rep(self.feats),
            pos=rep(self.pos),
            rope=pair(self.rope),
            mask=opt(self.mask),
            fps_feats=rep(self.fps_feats),
            fps_rope=pair(self.fps_rope),
            fps_mask=opt(self.fps_mask),
            lang=rep(self.lang),
            lang_mask=opt(self.lang_mask),
            ee=opt(self.ee),
            cross_kv=None if self.cross_kv is None else [pair(kv) for kv in self.cross_kv],
            lang_kv=None if self.lang_kv is None else pair(self.lang_kv),
            self0_kv=None if self.self0_kv is None else pair(self.self0_kv),
        )


class FiLMBlock(nn.Module):
    """A relative attention layer followed by a feed-forward layer, both FiLM-modulated on their input."""

    def __init__(self, width: int, heads: int) -> None:
        super().__init__()
        self.attn = RelativeAttentionLayer(width, heads)
        self.ffn = FeedForward(width)

    def project_kv(self, value: torch.Tensor, rope: Rope) -> KV:
        return self.attn.attn.project_kv(value, rope)

    def forward(
        self,
        query: torch.Tensor,
        kv: KV,
        query_rope: Rope,
        film_attn: torch.Tensor | None,
        film_ffn: torch.Tensor | None,
        key_mask: torch.Tensor | None,
    ) -> torch.Tensor:
        out: torch.Tensor = self.ffn(self.attn(query, kv, query_rope, film_attn, key_mask), film_ffn)
        return out


class ControlModule(nn.Module):
    """The control module (MetaDP Fig. 3): per-site ``(γ, β)`` from the step ``t`` and the meta label ``m``.

    ``film(t, m) = P_t(SiLU(e_t)) + P_m(SiLU(e_m))``, ``e_t = MLP(sinusoid(t))``, ``e_m = Embedding(m)``;
    ``P_t``/``P_m`` are per-site linear maps ``F → 2F`` (stored stacked), zero-initialised, so the module is
    the identity at initialisation. Without the meta vector (ablation) only the ``t`` part exists.
    """

    def __init__(self, width: int, sites: int, num_labels: int, use_meta: bool) -> None:
        super().__init__()
        self.width, self.sites = width, sites
        self.time_mlp = nn.Sequential(nn.Linear(width, width), nn.ReLU(), nn.Linear(width, width))
        self.time_film = nn.Linear(width, sites * 2 * width)
        nn.init.zeros_(self.time_film.weight)
        nn.init.zeros_(self.time_film.bias)
        self.meta_embedding: nn.Embedding | None = None
        self.meta_film: nn.Linear | None = None
        if use_meta:
            self.meta_embedding = nn.Embedding(num_labels, width)
            self.meta_film = nn.Linear(width, sites * 2 * width)
            nn.init.zeros_(self.meta_film.weight)
            nn.init.zeros_(self.meta_film.bias)

    def time_part(self, t: torch.Tensor) -> torch.Tensor:
        """``t (S,)`` int → ``(S, sites, 2F)``."""
        e = self.time_mlp(sinusoidal_embedding(t, self.width))
        out: torch.Tensor = self.time_film(F.silu(e))
        return out.view(-1, self.sites, 2 * self.width)

    def meta_part(self, meta: torch.Tensor) -> torch.Tensor | None:
        """``meta (B,)`` label indices → ``(B, sites, 2F)``, or None without the meta vector."""
        if self.meta_embedding is None or self.meta_film is None:
            return None
        out: torch.Tensor = self.meta_film(F.silu(self.meta_embedding(meta)))
        return out.view(-1, self.sites, 2 * self.width)

    def forward(self, t: torch.Tensor, meta: torch.Tensor) -> torch.Tensor:
        """``t, meta (B,)`` → ``(B, sites, 2F)``."""
        film = self.time_part(t)
        m = self.meta_part(meta)
        return film if m is None else film + m


class MetaDPModel(nn.Module):
    """The MetaDP ε-network (see the module docstring). Build from a :class:`ModelConfig`.

    Args:
        cfg: the model configuration.
        load_backbone_weights: read ``cfg.backbone.weights`` (False when a checkpoint supplies all weights).
    """

    def __init__(self, cfg: ModelConfig, *, load_backbone_weights: bool = True) -> None:
        super().__init__()
        self.cfg = cfg
        w, h = cfg.width, cfg.heads
        backbone = build_backbone(cfg.backbone, load_weights=load_backbone_weights)
        frozen = cfg.backbone.frozen or cfg.backbone.kind == "clip_rn50"
        self.scene = SceneEncoder(backbone, w, cfg.token_level, cfg.fpn_top_level, frozen)
        self.rope = RotaryPositionEncoding3D(w)
        self.lang_proj = nn.Linear(cfg.language.dim, w)
        self.vl_layers = nn.ModuleList(
            [LanguageAttentionLayer(w, h, cfg.lang_dropout, ffn=True) for _ in range(cfg.vl_layers)]
        )
        self.ee_query: nn.Parameter | None = None
        self.ee_attn = nn.ModuleList()
        self.ee_ffn = nn.ModuleList()
        self.fuse: nn.Sequential | None = None
        if cfg.use_ee_token:
            self.ee_query = nn.Parameter(torch.randn(w))
            self.ee_attn = nn.ModuleList([RelativeAttentionLayer(w, h) for _ in range(cfg.ee_layers)])
            self.ee_ffn = nn.ModuleList([FeedForward(w) for _ in range(cfg.ee_layers)])
            self.fuse = nn.Sequential(nn.Linear(2 * w, w), nn.ReLU(), nn.Linear(w, w))
            if cfg.ee_fusion == "residual":  # starts as the identity on the noisy-keypose token
                last = cast(nn.Linear, self.fuse[2])
                nn.init.zeros_(last.weight)
                nn.init.zeros_(last.bias)
        self.traj_encoder = nn.Linear(9, w)
        self.traj_lang = LanguageAttentionLayer(w, h, cfg.lang_dropout, ffn=False)
        self.register_buffer("traj_sem", sinusoidal_embedding(torch.zeros(1), w)[None], persistent=False)
        self.cross = nn.ModuleList([FiLMBlock(w, h) for _ in range(cfg.cross_layers)])
        self.self_attn = nn.ModuleList([FiLMBlock(w, h) for _ in range(cfg.self_layers)])
        self.rot_branch = nn.ModuleList([FiLMBlock(w, h) for _ in range(cfg.branch_layers)])
        self.pos_branch = nn.ModuleList([FiLMBlock(w, h) for _ in range(cfg.branch_layers)])
        self.rot_proj = nn.Linear(w, w)
        self.rot_head = nn.Sequential(nn.Linear(w, w), nn.ReLU(), nn.Linear(w, 6))
        self.pos_proj = nn.Linear(w, w)
        self.pos_head = nn.Sequential(nn.Linear(w, w), nn.ReLU(), nn.Linear(w, 3))
        self.open_head = nn.Sequential(nn.Linear(w, w), nn.ReLU(), nn.Linear(w, 1))
        self.per_block = 2 if cfg.film_ffn else 1
        blocks = cfg.cross_layers + cfg.self_layers + 2 * cfg.branch_layers
        self.control = ControlModule(w, blocks * self.per_block, len(cfg.meta_labels), cfg.use_meta)

    # ---- encoding ---------------------------------------------------------------------------------

    def _rope(self, xyz: torch.Tensor) -> Rope:
        """Rotary code of ``xyz (B, N, 3)`` in the packed head layout of the attention layers
        (:func:`~metadp_deploy.policy.attention.pack_rope`), ``(B, N, P)`` each."""
        return pack_rope(self.rope(xyz), self.cfg.width, self.cfg.heads)

    def encode(
        self,
        rgb: torch.Tensor,
        pcd: torch.Tensor,
        lang: torch.Tensor,
        lang_mask: torch.Tensor | None,
        ee_pos: torch.Tensor,
    ) -> SceneContext:
        """Encode one observation batch.

        Args:
            rgb: ``(B, ncam, 3, H, W)`` in [0, 1].
            pcd: ``(B, ncam, 3, H, W)`` workspace-normalised xyz, NaN where invalid.
            lang: ``(B, L, D_lang)`` instruction token embeddings; ``lang_mask (B, L)`` True = real token.
            ee_pos: ``(B, 3)`` workspace-normalised current end-effector position.
        """
        feats, pos, valid = self.scene(rgb, pcd)
        n_valid = valid.sum(dim=1)
        if bool((n_valid == 0).any()):
            bad = torch.nonzero(n_valid == 0).flatten().tolist()
            raise ValueError(f"pcd: batch item(s) {bad} have no valid point (all NaN) in any scene token")
        if self.cfg.token_crop is not None:
            inside = valid & (pos.abs() <= self.cfg.token_crop).all(dim=-1)
            valid = torch.where(inside.any(dim=1, keepdim=True), inside, valid)
        mask = None if bool(valid.all()) else valid
        if lang_mask is not None and bool(lang_mask.all()):
            lang_mask = None
        lang_f = self.lang_proj(lang)
        for layer in self.vl_layers:
            vl = cast(LanguageAttentionLayer, layer)
            feats = vl(feats, vl.attn.project_kv(lang_f, None), lang_mask)
        rope = self._rope(pos)
        ee = None
        if self.ee_query is not None:
            ee = self.ee_query.expand(feats.shape[0], 1, -1)
            ee_rope = self._rope(ee_pos[:, None])
            for attn_m, ffn in zip(self.ee_attn, self.ee_ffn, strict=True):
                attn = cast(RelativeAttentionLayer, attn_m)
                ee = ffn(attn(ee, attn.attn.project_kv(feats, rope), ee_rope, None, mask))
        k = max(feats.shape[1] // self.cfg.fps_factor, 1)
        space = feats if self.cfg.fps_space == "feature" else pos
        idx, fps_mask = farthest_point_sample(space, k, mask)
        gather = idx[..., None].expand(-1, -1, feats.shape[-1])
        fps_feats = torch.gather(feats, 1, gather)
        gather = idx[..., None].expand(-1, -1, rope[0].shape[-1])
        fps_rope = (torch.gather(rope[0], 1, gather), torch.gather(rope[1], 1, gather))
        return SceneContext(
            feats=feats,
            pos=pos,
            rope=rope,
            mask=mask,
            fps_feats=fps_feats,
            fps_rope=fps_rope,
            fps_mask=None if bool(fps_mask.all()) else fps_mask,
            lang=lang_f,
            lang_mask=lang_mask,
            ee=ee,
        )

    def prepare_cache(self, ctx: SceneContext) -> SceneContext:
        """Fill the step-independent keys/values of ``ctx`` (in place; returns it)."""
        ctx.cross_kv = [blk.project_kv(ctx.feats, ctx.rope) for blk in _blocks(self.cross)]
        ctx.lang_kv = self.traj_lang.attn.project_kv(ctx.lang, None)
        if len(self.self_attn) > 0:
            ctx.self0_kv = _blocks(self.self_attn)[0].project_kv(ctx.fps_feats, ctx.fps_rope)
        return ctx

    # ---- denoising head ---------------------------------------------------------------------------

    def _film(self, film: torch.Tensor, block: int) -> tuple[torch.Tensor, torch.Tensor | None]:
        i = block * self.per_block
        return film[:, i], (film[:, i + 1] if self.per_block == 2 else None)

    def _branch(
        self,
        blocks: nn.ModuleList,
        tokens: torch.Tensor,
        rope: Rope,
        mask: torch.Tensor | None,
        film: torch.Tensor,
        first_block: int,
        naive: bool,
    ) -> torch.Tensor:
        x = tokens
        last = len(blocks) - 1
        for j, blk in enumerate(_blocks(blocks)):
            fa, ff = self._film(film, first_block + j)
            kv = blk.project_kv(x, rope)
            if j == last and not naive:
                x = blk(x[:, :1], kv, (rope[0][:, :1], rope[1][:, :1]), fa, ff, mask)
            else:
                x = blk(x, kv, rope, fa, ff, mask)
        return x[:, 0]

    def head(
        self, ctx: SceneContext, x_t: torch.Tensor, film: torch.Tensor, *, naive: bool = False
    ) -> torch.Tensor:
        """One denoising evaluation.

        Args:
            ctx: the encoded observation (cached or not).
            x_t: ``(B, 9)`` noisy ``[pos (normalised), rot 6D]``.
            film: ``(B, sites, 2F)`` from :class:`ControlModule`.
            naive: recompute everything (ignore the cache) and run the last branch layers in full.

        Returns:
            ``(B, 10)``: ``[ε_pos (3), ε_rot (6), open_logit (1)]``.
        """
        use_cache = ctx.cached and not naive
        traj = self.traj_encoder(x_t)[:, None]
        traj_rope = self._rope(x_t[:, None, :3])
        lang_kv = (
            ctx.lang_kv
            if use_cache and ctx.lang_kv is not None
            else self.traj_lang.attn.project_kv(ctx.lang, None)
        )
        sem: torch.Tensor = self.traj_sem  # type: ignore[assignment]
        traj = self.traj_lang(traj, lang_kv, ctx.lang_mask, sem_pos=sem) + sem
        if self.fuse is not None and ctx.ee is not None:
            fused = self.fuse(torch.cat([traj, ctx.ee], dim=-1))
            traj = traj + fused if self.cfg.ee_fusion == "residual" else fused
        block = 0
        for i, blk in enumerate(_blocks(self.cross)):
            kv = (
                ctx.cross_kv[i]
                if use_cache and ctx.cross_kv is not None
                else blk.project_kv(ctx.feats, ctx.rope)
            )
            fa, ff = self._film(film, block)
            traj = blk(traj, kv, traj_rope, fa, ff, ctx.mask)
            block += 1
        tokens = torch.cat([traj, ctx.fps_feats], dim=1)
        rope = _cat_rope(traj_rope, ctx.fps_rope)
        mask = None
        if ctx.fps_mask is not None:
            mask = torch.cat([torch.ones_like(ctx.fps_mask[:, :1]), ctx.fps_mask], dim=1)
        for i, blk in enumerate(_blocks(self.self_attn)):
            if i == 0 and use_cache and ctx.self0_kv is not None:
                k0, v0 = blk.project_kv(traj, traj_rope)
                kv = (torch.cat([k0, ctx.self0_kv[0]], dim=2), torch.cat([v0, ctx.self0_kv[1]], dim=2))
            else:
                kv = blk.project_kv(tokens, rope)
            fa, ff = self._film(film, block)
            tokens = blk(tokens, kv, rope, fa, ff, mask)
            block += 1
        nb = len(self.rot_branch)
        rot = self._branch(self.rot_branch, tokens, rope, mask, film, block, naive)
        pos = self._branch(self.pos_branch, tokens, rope, mask, film, block + nb, naive)
        rot_eps = self.rot_head(self.rot_proj(rot))
        pos_f = self.pos_proj(pos)
        return torch.cat([self.pos_head(pos_f), rot_eps, self.open_head(pos_f)], dim=-1)

    def forward(
        self,
        rgb: torch.Tensor,
        pcd: torch.Tensor,
        lang: torch.Tensor,
        lang_mask: torch.Tensor | None,
        ee_pos: torch.Tensor,
        x_t: torch.Tensor,
        t: torch.Tensor,
        meta: torch.Tensor,
        *,
        naive: bool = False,
    ) -> torch.Tensor:
        """Full evaluation (training): encode + one head pass; ``t, meta (B,)`` int64. → ``(B, 10)``."""
        ctx = self.encode(rgb, pcd, lang, lang_mask, ee_pos)
        return self.head(ctx, x_t, self.control(t, meta), naive=naive)

    def num_parameters(self, trainable_only: bool = True) -> int:
        """Parameter count (trainable only by default, like 3D Diffuser Actor's ``count_parameters``)."""
        return sum(p.numel() for p in self.parameters() if p.requires_grad or not trainable_only)


SampleMode = Literal["cached", "uncached", "naive"]
