"""The span-weighted SFT loss and the TPO loss, against their definitions (paper §3.3, §3.4)."""

import math

import pytest
import torch

from llavida_core.answer import SPAN_META, SPAN_OTHER, SPAN_PROMPT, SPAN_REASONING, SPAN_TRAJECTORY
from llavida_core.training.loss import (
    chosen_nll,
    dpo_loss,
    sequence_logps,
    span_nll_means,
    span_weights,
    token_nll,
    weighted_loss,
    weighted_sum,
)


def _random_batch(seed, b=3, t=12, v=17):
    g = torch.Generator().manual_seed(seed)
    logits = torch.randn(b, t, v, generator=g)
    labels = torch.randint(0, v, (b, t), generator=g)
    spans = torch.randint(0, 5, (b, t), generator=g)
    spans[:, :3] = SPAN_PROMPT
    labels[spans == SPAN_PROMPT] = -100
    return logits, labels, spans


def test_span_weights_follow_design_rules():
    spans = torch.tensor([[SPAN_PROMPT, SPAN_OTHER, SPAN_REASONING, SPAN_META, SPAN_TRAJECTORY, SPAN_OTHER]])
    labels = torch.tensor([[-100, 5, 6, 7, 8, -100]])
    w = span_weights(spans, labels, 1.2)
    assert w[0].tolist() == pytest.approx([0.0, 1.0, 1.0, 1.2, 1.2, 0.0])


def test_weighted_loss_equals_explicit_formula():
    logits, labels, spans = _random_batch(0)
    lam = 1.2
    w = span_weights(spans, labels, lam)
    logp = torch.log_softmax(logits, -1)
    num = den = 0.0
    by_span = {SPAN_REASONING: 0.0, SPAN_META: 0.0, SPAN_TRAJECTORY: 0.0, SPAN_OTHER: 0.0}
    for i in range(labels.shape[0]):
        for t in range(1, labels.shape[1]):
            if labels[i, t] == -100:
                continue
            nll = -float(logp[i, t - 1, labels[i, t]])
            num += float(w[i, t]) * nll
            den += float(w[i, t])
            by_span[int(spans[i, t])] += nll
    got = float(weighted_loss(logits, labels, w))
    assert got == pytest.approx(num / den, rel=1e-5)
    # L = L_reason + λ (L_traj + L_meta) (+ other assistant tokens at weight 1), up to the one normaliser
    decomposed = (by_span[SPAN_REASONING] + by_span[SPAN_OTHER] + lam * (by_span[SPAN_TRAJECTORY]
                                                                          + by_span[SPAN_META])) / den
    assert got == pytest.approx(decomposed, rel=1e-5)


def test_lambda_changes_only_meta_and_trajectory_weight():
    logits, labels, spans = _random_batch(1)
    a = weighted_sum(logits, labels, span_weights(spans, labels, 1.0))
    b = weighted_sum(logits, labels, span_weights(spans, labels, 2.0))
    assert float(b[1]) > float(a[1])  # more weight mass
    assert float(weighted_loss(logits, labels, span_weights(spans, labels, 0.0))) > 0


def test_global_normalisation_equals_one_big_batch_under_accumulation_and_ranks():
    """Σ over micro-batches (GA) and ranks of Σw·nll / Σw_global == the loss of the concatenated batch."""
    parts = [_random_batch(s, b=1 + s % 2, t=12) for s in range(4)]
    weights = [span_weights(s, lab, 1.2) for _, lab, s in parts]
    big = weighted_loss(torch.cat([p[0] for p in parts]), torch.cat([p[1] for p in parts]), torch.cat(weights))
    global_w = sum(float(w[:, 1:].sum()) for w in weights)
    # 2 ranks x 2 accumulation steps: each rank scales by num_processes, DDP then averages gradients.
    ranks = [[0, 1], [2, 3]]
    per_rank = [sum(weighted_sum(parts[i][0], parts[i][1], weights[i])[0] / global_w * 2 for i in r)
                for r in ranks]
    assert float(sum(per_rank) / 2) == pytest.approx(float(big), rel=1e-5)
    # whereas averaging per-micro-batch means (the naive Trainer default) differs on uneven batches
    naive = sum(float(weighted_loss(p[0], p[1], w)) for p, w in zip(parts, weights)) / 4
    assert naive != pytest.approx(float(big), rel=1e-4)


def test_span_nll_means_reports_each_span():
    logits, labels, spans = _random_batch(2)
    means = span_nll_means(logits, labels, spans)
    assert set(means) <= {"other", "reasoning", "meta_action", "trajectory"}
    nll = token_nll(logits, labels)
    m = (spans[:, 1:] == SPAN_TRAJECTORY) & labels[:, 1:].ne(-100)
    assert means["trajectory"] == pytest.approx(float(nll[m].mean()), rel=1e-5)


def test_dpo_loss_matches_the_paper_formula():
    beta = 0.1
    pc, pr, rc, rr = (torch.tensor([-10.0, -3.0]), torch.tensor([-12.0, -2.0]), torch.tensor([-11.0, -2.5]),
                      torch.tensor([-11.5, -2.5]))
    got = dpo_loss(pc, pr, rc, rr, beta)
    for i in range(2):
        delta_theta = float(pc[i] - pr[i])
        delta_ref = float(rc[i] - rr[i])
        want = -math.log(1 / (1 + math.exp(-beta * (delta_theta - delta_ref))))
        assert float(got[i]) == pytest.approx(want, rel=1e-6)
    # equal policy and reference -> log 2
    assert float(dpo_loss(pc, pr, pc, pr, beta)[0]) == pytest.approx(math.log(2))


def test_sequence_logps_sums_answer_tokens_only():
    logits, labels, _ = _random_batch(3, b=2)
    logp = torch.log_softmax(logits, -1)
    want = [sum(float(logp[i, t - 1, labels[i, t]]) for t in range(1, labels.shape[1]) if labels[i, t] != -100)
            for i in range(2)]
    assert sequence_logps(logits, labels).tolist() == pytest.approx(want, rel=1e-5)


def test_chosen_nll_is_the_mean_token_nll_of_the_chosen_rows():
    logits, labels, _ = _random_batch(4, b=2)
    nll = token_nll(logits, labels)
    valid = labels[:, 1:] != -100
    want = float(nll[valid].sum() / valid.sum())
    assert float(chosen_nll(sequence_logps(logits, labels), labels)) == pytest.approx(want, rel=1e-6)
