"""A query decoded on cluster representatives only answers as the full per-Gaussian decode does."""

from __future__ import annotations

from types import SimpleNamespace

import pytest
import torch
import torch.nn.functional as F

from ilov3splat_ns.query.scene_query import answer_queries
from ilov3splat_ns.query.selection import SelectionConfig

DIM = 32
SIZES = [2000, 600, 300, 40, 1000, 700]  # instance sizes; instances 0 and 3 share a stage-1 cluster, so do 4 and 5
SEMANTIC = [0, 1, 2, 0, 3, 3]


class StubRun:
    """The part of TrainedRun a query reads: per-instance embeddings with per-Gaussian noise; the 'decoder' turns
    towards a second embedding as the scale grows, so the sweep has a best scale per object."""

    device = torch.device("cpu")

    def __init__(self, seed: int = 0):
        gen = torch.Generator().manual_seed(seed)
        self.objects = F.normalize(torch.randn(len(SIZES) + 1, DIM, generator=gen), dim=-1)
        labels = torch.cat([torch.full((n,), k) for k, n in enumerate(SIZES)] + [torch.full((300,), -1)])
        perm = torch.randperm(labels.shape[0], generator=gen)
        self.labels = labels[perm]
        semantic = torch.tensor(SEMANTIC + [-1])[self.labels]  # noise maps to the last entry, -1
        self.semantic = torch.where(self.labels >= 0, semantic, -1)
        base = torch.where(self.labels[:, None] >= 0, self.objects[self.labels.clamp_min(0)], self.objects[-1])
        alt = self.objects[(self.labels.clamp_min(0) + 1) % len(SIZES)]
        self.codes = torch.cat([base + 0.35 * torch.randn(base.shape, generator=gen), alt], dim=1)
        self.calls = []

    def text_encoder(self):
        objects = self.objects

        class Encoder:
            def encode_text(self, texts):
                gen = torch.Generator().manual_seed(7)
                noise = torch.randn(len(texts), DIM, generator=gen)
                return F.normalize(torch.stack([objects[int(t[-1])] if t.startswith("obj:") else noise[i]
                                                for i, t in enumerate(texts)]), dim=-1)  # fmt: skip

        return Encoder()

    def clustering(self, config=None):
        k = len(SIZES)
        return SimpleNamespace(
            labels=self.labels, semantic_labels=self.semantic, num_instances=k,
            centroids=torch.arange(k * 3.0).reshape(k, 3),
            bbox_min=torch.zeros(k, 3), bbox_max=torch.ones(k, 3),
        )  # fmt: skip

    def language_codes(self, indices=None):
        self.calls.append(self.codes.shape[0] if indices is None else indices.shape[0])
        return self.codes if indices is None else self.codes[indices]

    def decode_language(self, codes, scale):
        return F.normalize(codes[:, :DIM] + 2.0 * scale * codes[:, DIM:], dim=-1)


@pytest.mark.parametrize("score_level", ["instance", "semantic"])
@pytest.mark.parametrize("negatives", [(), ("obj:4",)])
def test_representatives_answer_as_the_full_decode(score_level, negatives):
    run = StubRun()
    texts = ["obj:0", "obj:2", "obj:5", "a thing that is absent"]
    kwargs = dict(selection=SelectionConfig(threshold=0.9, score_level=score_level), negatives=negatives)
    fast = answer_queries(run, texts, decode="representatives", **kwargs)
    assert max(run.calls) <= 256 * len(SIZES)  # never a per-Gaussian decode
    run.calls.clear()
    full = answer_queries(run, texts, decode="all", **kwargs)
    assert max(run.calls) == run.codes.shape[0]
    kept = []
    for a, b in zip(fast, full):
        assert a.scale == b.scale
        assert [i.id for i in a.selection.instances] == [i.id for i in b.selection.instances]
        assert torch.equal(a.selection.mask, b.selection.mask)
        for x, y in zip(a.selection.instances, b.selection.instances):
            assert torch.equal(x.gaussian_indices, y.gaussian_indices) and torch.equal(x.centroid, y.centroid)
            assert x.score == pytest.approx(y.score, abs=0.04)
        assert torch.equal(a.selection.kept, b.selection.kept)
        torch.testing.assert_close(
            a.selection.cluster_scores, b.selection.cluster_scores, rtol=0, atol=0.04
        )  # 256 of 2000: an estimate
        kept.append(sorted(i.id for i in a.selection.instances))
    # the answers themselves (the full decode's, equal above): object 0 among those kept for "obj:0", object 2 alone
    # for "obj:2", nothing for the absent query
    assert 0 in kept[0] and kept[1] == [2] and kept[3] == []
