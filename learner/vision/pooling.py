"""Pooling a frozen ViT's tokens into one feature vector for a control policy.

- "cls": the CLS token (MVP's embedding);
- "mean": the mean of the patch tokens;
- "map": multi-head attention pooling, a learned query attending over the patch tokens, trained with the
  policy: the revisit paper's headline setting (after Voltron's MAP; here the attention alone, the policy's MLP
  follows it);
- SpatialSoftArgmax (the RL policy's "keypoints" pooling, learner.rl.actor_critic): K learned scores per patch
  token, a softmax over the patches for each, and the expected image coordinates of each of the K keypoints
  (Levine et al. 2016, "End-to-End Training of Deep Visuomotor Policies"; robomimic's SpatialSoftmax). Mean and
  MAP pool the tokens' contents, and where in the image a thing is survives them only through what the
  position embedding left in the contents; keypoints hand the policy that position as two numbers.

MAP is torch's nn.MultiheadAttention with one learned query: the same parameters (in_proj_weight/bias,
out_proj), the same function. Its forward runs in a cheaper order that one query allows:
- the key projection folds into the query: q_h . (W_k,h x_i + b_k,h) = (W_k,h^T q_h) . x_i + q_h . b_k,h, and
  the constant cancels in the softmax over i;
- the value projection commutes with the attention-weighted sum, since the weights sum to 1:
  sum_i a_hi (W_v,h x_i + b_v,h) = W_v,h (sum_i a_hi x_i) + b_v,h.
So the D x D projections act on H pooled vectors instead of on L tokens, L / H times fewer multiply-adds, and
behaviour cloning on cached tokens is no longer bound by those projections. tests/test_bc.py checks the result
against nn.MultiheadAttention.
"""

import math

import torch
from torch import nn

POOLINGS = ("cls", "mean", "map")
"""The poolings, as the benchmark's tables name them."""


class AttentivePooling(nn.Module):
    """One learned query attending over the tokens with num_heads heads, as nn.MultiheadAttention."""

    def __init__(self, dim: int, num_heads: int):
        super().__init__()
        if dim % num_heads:
            raise ValueError(f"MAP: width {dim} is not a multiple of num_heads {num_heads}")
        self.num_heads = num_heads
        self.query = nn.Parameter(torch.empty(1, 1, dim))
        self.in_proj_weight = nn.Parameter(torch.empty(3 * dim, dim))
        self.in_proj_bias = nn.Parameter(torch.zeros(3 * dim))
        self.out_proj = nn.Linear(dim, dim)
        nn.init.trunc_normal_(self.query, std=0.02)
        nn.init.xavier_uniform_(self.in_proj_weight)  # as nn.MultiheadAttention's _reset_parameters
        nn.init.zeros_(self.out_proj.bias)

    def attention(self, tokens: torch.Tensor) -> torch.Tensor:
        """tokens: (N, L, D) -> attention weights (N, H, L), summing to 1 over L."""
        d = tokens.shape[-1]
        head = d // self.num_heads
        w_q, w_k, _ = self.in_proj_weight.chunk(3)
        b_q, _, _ = self.in_proj_bias.chunk(3)
        q = (self.query[0, 0] @ w_q.T + b_q).view(self.num_heads, head)  # (H, d_h)
        keys = torch.einsum("hc,hcd->hd", q, w_k.view(self.num_heads, head, d)) / math.sqrt(head)  # (H, D)
        n, length, _ = tokens.shape
        logits = (tokens.reshape(n * length, d) @ keys.T).view(n, length, self.num_heads)  # one matmul
        return torch.softmax(logits, dim=1).transpose(1, 2)

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        """tokens: (N, L, D) -> (N, D)."""
        n, _, d = tokens.shape
        head = d // self.num_heads
        _, _, w_v = self.in_proj_weight.chunk(3)
        _, _, b_v = self.in_proj_bias.chunk(3)
        pooled = torch.bmm(self.attention(tokens), tokens)  # (N, H, D)
        values = torch.einsum("nhd,hcd->nhc", pooled, w_v.view(self.num_heads, head, d)) + b_v.view(-1, head)
        return self.out_proj(values.reshape(n, d))


class SpatialSoftArgmax(nn.Module):
    """Patch tokens on a square grid -> the expected (x, y) of K keypoints, each a softmax over the patches of a
    learned linear score of their tokens. Coordinates are the patch centres, in [-1, 1] from left to right and
    from top to bottom."""

    coordinates: torch.Tensor
    """(L, 2): each patch's centre (x, y), a buffer."""

    def __init__(self, dim: int, num_keypoints: int, num_patches: int):
        super().__init__()
        side = math.isqrt(num_patches)
        if side * side != num_patches:
            raise ValueError(f"keypoints need a square grid of patches, got {num_patches}")
        if num_keypoints <= 0:
            raise ValueError(f"num_keypoints must be positive, got {num_keypoints}")
        self.scores = nn.Linear(dim, num_keypoints)
        centres = (torch.arange(side, dtype=torch.float32) + 0.5) / side * 2 - 1
        y, x = torch.meshgrid(centres, centres, indexing="ij")  # patches in row-major order, as the ViT's
        self.register_buffer("coordinates", torch.stack([x.flatten(), y.flatten()], dim=1), persistent=False)

    def attention(self, tokens: torch.Tensor) -> torch.Tensor:
        """tokens: (N, L, D) -> each keypoint's weights over the patches (N, K, L), summing to 1 over L."""
        return torch.softmax(self.scores(tokens), dim=1).transpose(1, 2)

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        """tokens: (N, L, D) -> (N, 2K): x1, y1, x2, y2, ..."""
        return (self.attention(tokens) @ self.coordinates).flatten(1)


class TokenPooling(nn.Module):
    """tokens (N, 1 + L, D), CLS first -> (N, D) by one of POOLINGS."""

    def __init__(self, kind: str, dim: int, num_heads: int):
        super().__init__()
        if kind not in POOLINGS:
            raise ValueError(f"pooling must be one of {POOLINGS}, got {kind!r}")
        self.kind = kind
        self.map = AttentivePooling(dim, num_heads) if kind == "map" else None

    @property
    def trainable(self) -> bool:
        """Whether the pooling has parameters (MAP); the others can pool a whole data set once."""
        return self.map is not None

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        if self.kind == "cls":
            return tokens[:, 0]
        if self.map is None:
            return tokens[:, 1:].mean(dim=1)
        return self.map(tokens[:, 1:])

    def pool_patches(self, patches: torch.Tensor) -> torch.Tensor:
        """MAP only: patch tokens (N, L, D), the CLS already left out -> (N, D). A trainer that keeps its data set's
        patch tokens contiguous pools batches of them without the copy that slicing the CLS off each batch makes."""
        if self.map is None:
            raise ValueError(f"pool_patches is MAP's; this pooling is {self.kind!r}")
        return self.map(patches)
