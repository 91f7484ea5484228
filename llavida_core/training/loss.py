"""The span-weighted SFT loss of §3.3: L = L_reason + λ (L_traj + L_meta).

Per-token weights come from the span ids the backbone's ``encode`` aligned through image-token expansion
(docs/data-format.md "Loss spans"): reasoning 1, meta-action λ, trajectory λ, other assistant tokens 1, prompt and
image tokens 0. The loss is Σ w·nll / Σ w over the *global* batch (every micro-batch of one optimizer
step on every process), so gradient accumulation and several processes give the loss of one big batch.
"""

from __future__ import annotations

from llavida_core.answer import SPAN_META, SPAN_NAMES, SPAN_PROMPT, SPAN_TRAJECTORY

IGNORE_INDEX = -100


def span_weights(span_ids, labels, lam: float):
    """Weight per token (float32, same shape as ``span_ids``); 0 where ``labels`` is ignored."""
    import torch

    span_ids = torch.as_tensor(span_ids)
    w = torch.ones(span_ids.shape, dtype=torch.float32)
    w[(span_ids == SPAN_META) | (span_ids == SPAN_TRAJECTORY)] = float(lam)
    w[span_ids == SPAN_PROMPT] = 0.0
    if labels is not None:
        w[torch.as_tensor(labels) == IGNORE_INDEX] = 0.0
    return w


def token_nll(logits, labels):
    """Per-position negative log-likelihood of ``labels[:, 1:]`` under ``logits[:, :-1]`` (fp32)."""
    import torch.nn.functional as F

    targets = labels[:, 1:]
    logits = logits[:, :-1].float()
    nll = F.cross_entropy(logits.reshape(-1, logits.shape[-1]), targets.reshape(-1).clamp_min(0),
                          reduction="none").view(targets.shape)
    return nll * targets.ne(IGNORE_INDEX)


def weighted_sum(logits, labels, weights, nll=None):
    """(Σ w·nll, Σ w) of one micro-batch, with ``weights`` aligned to ``labels`` (unshifted).

    ``nll``: :func:`token_nll` of these logits and labels, when the caller already has it."""
    w = weights[:, 1:].to(logits.device).float()
    nll = token_nll(logits, labels) if nll is None else nll
    return (w * nll).sum(), w.sum()


def weighted_loss(logits, labels, weights, normalizer=None):
    """Σ w·nll / normalizer; ``normalizer`` = Σ w of the global batch (default: this batch's Σ w)."""
    import torch

    num, den = weighted_sum(logits, labels, weights)
    norm = den if normalizer is None else torch.as_tensor(normalizer, dtype=num.dtype, device=num.device)
    return num / norm.clamp_min(1e-12)


def span_nll_sums(nll, labels, span_ids) -> dict[str, tuple[float, int]]:
    """(Σ nll, tokens) per span name from a :func:`token_nll` (L_reason, L_meta, L_traj logged apart)."""
    import torch

    nll = nll.detach()
    spans = torch.as_tensor(span_ids)[:, 1:].to(nll.device)
    valid = labels[:, 1:].ne(IGNORE_INDEX)
    out = {}
    for span_id, name in SPAN_NAMES.items():
        if span_id == SPAN_PROMPT:
            continue
        m = (spans == span_id) & valid
        if m.any():
            out[name] = (float(nll[m].sum()), int(m.sum()))
    return out


def span_nll_means(logits, labels, span_ids) -> dict[str, float]:
    """Mean nll per span name."""
    return {name: total / n for name, (total, n) in span_nll_sums(token_nll(logits, labels), labels,
                                                                    span_ids).items()}


# ---------------------------------------------------------------- TPO (DPO objective, §3.4 eq. dpo)
def sequence_logps(logits, labels):
    """Σ log p of the answer tokens (labels != -100) per row: log π(y | V, I)."""
    return -token_nll(logits, labels).sum(dim=-1)


def chosen_nll(chosen_logps, chosen_labels):
    """Mean NLL per answer token of y+ over the batch (trl's ``rpo_alpha`` term)."""
    tokens = chosen_labels[:, 1:].ne(IGNORE_INDEX).sum().clamp(min=1)
    return -chosen_logps.sum() / tokens


def dpo_loss(policy_chosen, policy_rejected, ref_chosen, ref_rejected, beta: float):
    """-log σ(β (Δθ − Δref)) per pair, Δ = log π(y+) − log π(y−) (the paper's TPO loss, eq. dpo)."""
    import torch.nn.functional as F

    margin = (policy_chosen - policy_rejected) - (ref_chosen - ref_rejected)
    return -F.logsigmoid(beta * margin)


# ---------------------------------------------------------------- GRPO (online RL, not in the paper)
def token_logps(logits, labels):
    """Per-position log p of ``labels[:, 1:]`` (0 where the label is ignored) and the answer-token mask."""
    return -token_nll(logits, labels), labels[:, 1:].ne(IGNORE_INDEX).float()


def group_advantages(rewards: list[float], scale: str = "std"):
    """GRPO's advantages of one group: r - mean, divided by the group's std (``"std"``) or not (``"none"``);
    all zero when every answer has the same reward (nothing to prefer)."""
    import numpy as np

    r = np.asarray(rewards, dtype=np.float64)
    centred = r - r.mean()
    if scale == "std":
        std = r.std()
        return (centred / std if std > 1e-8 else np.zeros_like(r)).tolist()
    return centred.tolist()


def grpo_loss(logps, old_logps, ref_logps, mask, advantages, *, beta: float, clip_eps: float):
    """The clipped policy-gradient loss with a KL penalty, per answer token, averaged over each answer's
    tokens and then over answers (GRPO's form). All inputs (N, T) except ``advantages`` (N,).

    Returns ``(loss, stats)``: stats = mean KL per token and the share of tokens whose ratio was clipped."""
    import torch

    ratio = torch.exp(logps - old_logps)
    adv = advantages[:, None].to(logps.dtype)
    clipped = ratio.clamp(1 - clip_eps, 1 + clip_eps)
    per_token = -torch.min(ratio * adv, clipped * adv)
    kl = torch.zeros_like(logps)
    if beta:
        delta = ref_logps - logps
        kl = torch.exp(delta) - delta - 1  # k3: an unbiased, non-negative estimate of KL(π || π_ref)
        per_token = per_token + beta * kl
    tokens = mask.sum(-1).clamp_min(1)
    loss = ((per_token * mask).sum(-1) / tokens).mean()
    n = mask.sum().clamp_min(1)
    stats = {"kl": float((kl.detach() * mask).sum() / n),
             "clip_ratio": float((((ratio.detach() - clipped.detach()).abs() > 0).float() * mask).sum() / n)}
    return loss, stats
