"""Noise-prediction network ε_θ(x_t, O_t, t): the time-series transformer of thesis §3.1.5 / §4.3.

Architecture (Chi et al.'s ``TransformerForDiffusion``, observation as condition)::

    condition tokens   c_0 = time_mlp(sinusoidal(t))                        diffusion step first
                       c_j = Linear(cond_dim → d)(O_t[j-1])      j = 1 … T_o  (N_m·128 + 7 each)
                       c   = cond_encoder(dropout(c + cond_pos))            per-token MLP
    action tokens      a   = dropout(Linear(7 → d)(x_t) + action_pos)       T_p tokens
    decoder            nn.TransformerDecoder (pre-norm, GELU, n_layers, n_heads, ffn_mult·d),
                       causal self-attention mask on the actions (``tgt_is_causal=True``),
                       cross-attention to the memory c (all T_o + 1 tokens)
    head               LayerNorm → Linear(d → 7)

He (Kaiming-normal, fan-in, ReLU gain) initialisation of every linear weight (thesis §4.3),
zero biases, LayerNorm 1/0, position embeddings N(0, 0.02²).

Cached inference path. The condition encoder is a per-token MLP, so the T_o observation
tokens do not depend on the diffusion step. Cross-attention reads the memory only through
its keys K = c W_k + b_k and values V = c W_v + b_v, so per inference
:meth:`encode_condition` computes once, for every decoder layer, K and V of the T_o
observation tokens, already split into heads, and returns them packed as ``memory_obs`` with
shape ``(B, n_layers, 2, n_heads, T_o, d_head)`` (index 0 = keys, 1 = values; the head split
done here is work a step no longer does). :meth:`denoise_step` then
recomputes per step only what depends on the step: the time token c_0 (time MLP +
condition MLP) and its K, V in each layer (:meth:`time_kv`), the action tokens and the
decoder. The time token depends on the step alone, never on the observation, so
:meth:`time_kv` may also be computed ahead for all K inference steps in one batched call
(``DiffusionPolicy.sample`` does) or even tabulated for all T train steps once per set of
weights (an exporter's choice) and handed to ``denoise_step(..., time_kv=...)``, which
then skips the time path. ``denoise_step`` runs the same layers with the same weights as
:meth:`forward` (the attention blocks written out with the layers' own ``in_proj`` /
``out_proj`` weights and ``scaled_dot_product_attention``), so
``denoise_step(x, t, encode_condition(O)) == forward(x, t, O)`` up to float rounding
(tested with ``allclose``), with or without ``time_kv``. Both paths are plain tensor ops
(no data-dependent branches), ready for ONNX export as two graphs.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn


class SinusoidalPosEmb(nn.Module):
    """(B,) step → (B, dim): [sin(t ω_k), cos(t ω_k)], ω_k = 10000^(−k/(dim/2 − 1))."""

    def __init__(self, dim: int):
        super().__init__()
        half = dim // 2
        freqs = torch.exp(-math.log(10000.0) * torch.arange(half, dtype=torch.float32) / max(half - 1, 1))
        self.register_buffer("freqs", freqs, persistent=False)

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        args = t.to(self.freqs.dtype)[:, None] * self.freqs[None, :]
        return torch.cat([args.sin(), args.cos()], dim=-1)


class NoisePredictionTransformer(nn.Module):
    """ε_θ: (B, T_p, action_dim) noisy actions, (B,) steps, (B, T_o, cond_dim) condition → ε.

    ``cond_dim`` = N_m · latent_dim + 7 (per observation step). See the module docstring.
    """

    def __init__(
        self,
        cond_dim: int,
        action_dim: int = 7,
        obs_horizon: int = 2,
        pred_horizon: int = 10,
        d_model: int = 512,
        n_layers: int = 8,
        n_heads: int = 4,
        ffn_mult: int = 4,
        dropout: float = 0.1,
        causal_attn: bool = True,
    ):
        super().__init__()
        if d_model % n_heads:
            raise ValueError(f"d_model ({d_model}) must be divisible by n_heads ({n_heads})")
        self.cond_dim, self.action_dim = int(cond_dim), int(action_dim)
        self.obs_horizon, self.pred_horizon = int(obs_horizon), int(pred_horizon)
        self.d_model, self.n_layers, self.n_heads = int(d_model), int(n_layers), int(n_heads)
        self.d_head = self.d_model // self.n_heads
        self.causal_attn = bool(causal_attn)
        d = self.d_model

        self.action_emb = nn.Linear(action_dim, d)
        self.action_pos = nn.Parameter(torch.zeros(1, pred_horizon, d))
        self.time_mlp = nn.Sequential(SinusoidalPosEmb(d), nn.Linear(d, d), nn.Mish(), nn.Linear(d, d))
        self.obs_emb = nn.Linear(cond_dim, d)
        self.cond_pos = nn.Parameter(torch.zeros(1, 1 + obs_horizon, d))
        self.cond_encoder = nn.Sequential(nn.Linear(d, ffn_mult * d), nn.Mish(), nn.Linear(ffn_mult * d, d))
        self.drop = nn.Dropout(dropout)
        layer = nn.TransformerDecoderLayer(
            d, n_heads, ffn_mult * d, dropout, activation="gelu", batch_first=True, norm_first=True
        )
        self.decoder = nn.TransformerDecoder(layer, n_layers)
        self.ln_f = nn.LayerNorm(d)
        self.head = nn.Linear(d, action_dim)
        mask = torch.triu(torch.full((pred_horizon, pred_horizon), float("-inf")), diagonal=1)
        self.register_buffer("causal_mask", mask, persistent=False)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """He init (thesis §4.3) of all linear weights; zero biases; LayerNorm 1/0; pos-emb N(0, 0.02²)."""
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.kaiming_normal_(m.weight, mode="fan_in", nonlinearity="relu")
                if m.bias is not None:
                    nn.init.zeros_(m.bias)
            elif isinstance(m, nn.MultiheadAttention):
                nn.init.kaiming_normal_(m.in_proj_weight, mode="fan_in", nonlinearity="relu")
                nn.init.zeros_(m.in_proj_bias)
            elif isinstance(m, nn.LayerNorm):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)
        nn.init.normal_(self.action_pos, std=0.02)
        nn.init.normal_(self.cond_pos, std=0.02)

    # --- pieces shared by both paths ------------------------------------------------
    @staticmethod
    def _steps(timesteps: torch.Tensor | int, batch: int, device) -> torch.Tensor:
        t = torch.as_tensor(timesteps, device=device)
        if t.dim() == 0:
            t = t.expand(batch)
        return t

    def time_token(self, timesteps: torch.Tensor) -> torch.Tensor:
        """(B,) steps → (B, 1, d): the encoded diffusion-step condition token c_0."""
        return self.cond_encoder(self.drop(self.time_mlp(timesteps)[:, None, :] + self.cond_pos[:, :1]))

    def obs_tokens(self, cond: torch.Tensor) -> torch.Tensor:
        """(B, T_o, cond_dim) → (B, T_o, d): the encoded observation tokens c_1 … c_{T_o}."""
        return self.cond_encoder(self.drop(self.obs_emb(cond) + self.cond_pos[:, 1:]))

    def action_tokens(self, noisy_actions: torch.Tensor) -> torch.Tensor:
        return self.drop(self.action_emb(noisy_actions) + self.action_pos)

    def _check(self, noisy_actions: torch.Tensor, cond: torch.Tensor | None = None) -> None:
        if noisy_actions.shape[1:] != (self.pred_horizon, self.action_dim):
            raise ValueError(
                f"noisy_actions: expected (B, {self.pred_horizon}, {self.action_dim}), got {tuple(noisy_actions.shape)}"
            )
        if cond is not None and cond.shape[1:] != (self.obs_horizon, self.cond_dim):
            raise ValueError(f"cond: expected (B, {self.obs_horizon}, {self.cond_dim}), got {tuple(cond.shape)}")

    # --- full path (training) -------------------------------------------------------
    def forward(self, noisy_actions: torch.Tensor, timesteps: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        """(B, T_p, 7), (B,) or scalar, (B, T_o, cond_dim) → predicted noise (B, T_p, 7)."""
        self._check(noisy_actions, cond)
        t = self._steps(timesteps, noisy_actions.shape[0], noisy_actions.device)
        memory = torch.cat([self.time_token(t), self.obs_tokens(cond)], dim=1)
        h = self.action_tokens(noisy_actions)
        if self.causal_attn:
            h = self.decoder(h, memory, tgt_mask=self.causal_mask, tgt_is_causal=True)
        else:
            h = self.decoder(h, memory)
        return self.head(self.ln_f(h))

    # --- cached path (inference) ----------------------------------------------------
    def _kv_weights(self, layer: nn.TransformerDecoderLayer):
        mha = layer.multihead_attn
        d = self.d_model
        w, b = mha.in_proj_weight, mha.in_proj_bias
        return (w[:d], b[:d]), (w[d : 2 * d], b[d : 2 * d]), (w[2 * d :], b[2 * d :])

    def encode_condition(self, cond: torch.Tensor) -> torch.Tensor:
        """(B, T_o, cond_dim) → ``memory_obs`` (B, n_layers, 2, n_heads, T_o, d_head): per decoder layer
        the cross-attention keys (index 0) and values (1) of the observation tokens, split into heads.
        Once per inference."""
        if cond.shape[1:] != (self.obs_horizon, self.cond_dim):
            raise ValueError(f"cond: expected (B, {self.obs_horizon}, {self.cond_dim}), got {tuple(cond.shape)}")
        return self._memory_kv(self.obs_tokens(cond))

    def _memory_kv(self, tokens: torch.Tensor) -> torch.Tensor:
        """(B, n, d) memory tokens → (B, n_layers, 2, n_heads, n, d_head): every layer's keys and values."""
        kv = []
        for layer in self.decoder.layers:
            _, (wk, bk), (wv, bv) = self._kv_weights(layer)
            kv.append(torch.stack([self._heads(F.linear(tokens, wk, bk)), self._heads(F.linear(tokens, wv, bv))], dim=1))
        return torch.stack(kv, dim=1)

    # The batch stays -1 in the reshapes below and the causal mask is the stored buffer (not
    # ``is_causal``): an exported step graph then holds constant shapes and one constant mask instead
    # of per-layer Shape / Gather / Concat and Trilu / Where nodes that run at every step (307 → 179
    # nodes for the cpu preset, a few percent of its step time; docs/results.md, "int8 denoiser").
    def _heads(self, x: torch.Tensor) -> torch.Tensor:
        return x.reshape(-1, x.shape[1], self.n_heads, self.d_head).transpose(1, 2)

    def _merge(self, x: torch.Tensor) -> torch.Tensor:
        return x.transpose(1, 2).reshape(-1, x.shape[2], self.d_model)

    def _attend(self, q, k, v, mask: torch.Tensor | None, dropout_p: float) -> torch.Tensor:
        """softmax(q kᵀ / √d_head + mask) v, written out: ``scaled_dot_product_attention`` exports with
        its scale and key transpose computed from the runtime shapes (six extra nodes per block)."""
        scores = torch.matmul(q, k.transpose(-2, -1)) * (1.0 / math.sqrt(self.d_head))
        if mask is not None:
            scores = scores + mask
        weights = F.dropout(torch.softmax(scores, dim=-1), p=dropout_p, training=self.training)
        return torch.matmul(weights, v)

    def time_kv(self, timesteps: torch.Tensor) -> torch.Tensor:
        """(B,) steps → (B, n_layers, 2, n_heads, 1, d_head): per decoder layer the cross-attention
        key (0) and value (1) of the time token c_0, split into heads. Depends on the step only (not on the observation),
        so a sampler may compute it for all its steps in one batched call."""
        t = torch.as_tensor(timesteps, device=self.cond_pos.device).reshape(-1)
        return self._memory_kv(self.time_token(t))

    def denoise_step(
        self,
        noisy_actions: torch.Tensor,
        timesteps: torch.Tensor,
        memory_obs: torch.Tensor,
        time_kv: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Predicted noise (B, T_p, 7) from the cached ``memory_obs`` of :meth:`encode_condition`;
        equals :meth:`forward` on the same condition.

        ``time_kv``: optional precomputed :meth:`time_kv` of ``timesteps`` (B or 1, n_layers, 2, n_heads, 1, d_head);
        given, the step's time path (time MLP, condition MLP, its K/V) is skipped too.
        """
        self._check(noisy_actions)
        B = noisy_actions.shape[0]
        layout = (self.n_layers, 2, self.n_heads, self.obs_horizon, self.d_head)
        if memory_obs.shape[1:] != layout:
            raise ValueError(f"memory_obs: expected (B, {', '.join(map(str, layout))}), got {tuple(memory_obs.shape)}")
        if time_kv is None:
            time_kv = self.time_kv(self._steps(timesteps, B, noisy_actions.device))
        # keys / values of [time token ; observation tokens] for every layer: (B, L, 2, H, 1 + T_o, d_head)
        kv = torch.cat([time_kv.expand(B, -1, -1, -1, -1, -1), memory_obs], dim=4)
        h = self.action_tokens(noisy_actions)
        mask = self.causal_mask if self.causal_attn else None
        for i, layer in enumerate(self.decoder.layers):
            # self-attention block (pre-norm): TransformerDecoderLayer._sa_block written out
            sa = layer.self_attn
            q, k, v = F.linear(layer.norm1(h), sa.in_proj_weight, sa.in_proj_bias).chunk(3, dim=-1)
            att = self._attend(self._heads(q), self._heads(k), self._heads(v), mask, sa.dropout)
            h = h + layer.dropout1(sa.out_proj(self._merge(att)))
            # cross-attention block on the cached keys / values (_mha_block written out)
            mha = layer.multihead_attn
            (wq, bq), _, _ = self._kv_weights(layer)
            q = self._heads(F.linear(layer.norm2(h), wq, bq))
            att = self._attend(q, kv[:, i, 0], kv[:, i, 1], None, mha.dropout)
            h = h + layer.dropout2(mha.out_proj(self._merge(att)))
            # feed-forward block (_ff_block)
            y = layer.norm3(h)
            h = h + layer.dropout3(layer.linear2(layer.dropout(layer.activation(layer.linear1(y)))))
        return self.head(self.ln_f(h))
