"""The oracle text encoder's open vocabulary: exact category names keep their cached vectors, other text is
embedded compositionally (closed-form cosines)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from ilov3splat_ns.encoders.oracle import (
    COLOUR_WEIGHT,
    GENERIC_WEIGHT,
    MIN_SIMILARITY,
    OracleTextEncoder,
    category_embedding,
    concept_vector,
    text_concepts,
)
from ilov3splat_ns.query.relevancy import CANONICAL_NEGATIVES, lerf_relevancy

CATEGORIES = ["background", "blue box", "green cylinder", "red ball", "yellow cone"]  # the demo scene's


@pytest.fixture(scope="module")
def encoder() -> OracleTextEncoder:
    return OracleTextEncoder(CATEGORIES, 512, 0)


def _cos(encoder: OracleTextEncoder, a: str, b: str) -> float:
    return float(encoder.embed(a).astype(np.float64) @ encoder.embed(b).astype(np.float64))


def test_exact_category_names_keep_their_cached_embedding(encoder) -> None:
    for name in CATEGORIES:
        np.testing.assert_array_equal(encoder.embed(name), category_embedding(name, 512, 0))
        np.testing.assert_array_equal(encoder.embed(f"  {name.upper()} "), category_embedding(name, 512, 0))


def test_ball_is_nearer_red_ball_than_blue_box(encoder) -> None:
    to_red_ball, to_blue_box = _cos(encoder, "ball", "red ball"), _cos(encoder, "ball", "blue box")
    # The cosine with a category's embedding is the concept cosine: "ball" vs 0.6 "red" + "ball" is
    # 1/sqrt(1 + 0.6^2) = 0.857 for orthogonal word vectors (hashed 4096-d ones are within ~0.05 of that).
    expected = float(concept_vector("ball") @ concept_vector("red ball"))
    assert to_red_ball == pytest.approx(expected, abs=1e-6)
    assert to_red_ball == pytest.approx(1 / math.sqrt(1 + COLOUR_WEIGHT**2), abs=0.05)
    assert abs(to_blue_box) < 0.1 < to_red_ball - 0.7
    assert _cos(encoder, "red sphere", "red ball") == pytest.approx(1.0, abs=1e-6)  # a synonym
    assert _cos(encoder, "two red balls", "red ball") > _cos(encoder, "two red balls", "blue box") + 0.5


@pytest.mark.parametrize("text", ["table", "tabletop", "the table top", "Table-top", "desk"])
def test_table_words_are_the_background(encoder, text) -> None:
    # Oracle caches label the visible background (the table) "background".
    assert _cos(encoder, text, "background") == pytest.approx(1.0, abs=1e-6)
    assert max(abs(_cos(encoder, text, c)) for c in CATEGORIES[1:]) < 0.1


@pytest.mark.parametrize("text", ["a banana", "purple elephant", "zebra crossing", "red object"])
def test_unrelated_text_is_orthogonal_to_every_category(encoder, text) -> None:
    assert encoder.category_similarities(text) == {}
    assert max(abs(_cos(encoder, text, c)) for c in CATEGORIES) < 1e-5
    assert np.linalg.norm(encoder.embed(text)) == pytest.approx(1.0, abs=1e-6)


@pytest.mark.parametrize("text", CANONICAL_NEGATIVES + ("an item", "Objects"))
def test_generic_words_are_a_little_like_every_category(encoder, text) -> None:
    # GENERIC_WEIGHT times the normalised mean of the category embeddings, plus a part orthogonal to all of them.
    embeddings = np.stack([category_embedding(c, 512, 0).astype(np.float64) for c in CATEGORIES])
    mean = embeddings.sum(axis=0) / np.linalg.norm(embeddings.sum(axis=0))
    for name, row in zip(CATEGORIES, embeddings):
        assert _cos(encoder, text, name) == pytest.approx(GENERIC_WEIGHT * float(row @ mean), abs=1e-5)
        assert 0.25 < _cos(encoder, text, name) < 0.5  # ~0.8 / sqrt(5) for 5 near-orthogonal categories
    assert np.linalg.norm(encoder.embed(text)) == pytest.approx(1.0, abs=1e-6)


def test_relevancy_does_not_saturate_on_a_mixed_embedding(encoder) -> None:
    # A small cone's decoded embedding holds some table (its tiles contain table): cosine 0.27 to "table", 0.95 to
    # "yellow cone". Against generic negatives LERF relevancy ranks it far below the table itself, so the relative
    # threshold (0.85 x best) keeps only the table; with negatives orthogonal to the scene it would score
    # sigmoid(2.7) = 0.94.
    table, cone = category_embedding("background", 512, 0), category_embedding("yellow cone", 512, 0)
    mixed = 0.95 * cone + 0.27 * table
    phi = torch.from_numpy(np.stack([table, mixed / np.linalg.norm(mixed)]))
    negatives = encoder.encode_text(list(CANONICAL_NEGATIVES))
    to_table = lerf_relevancy(phi, encoder.encode_text(["table"])[0], negatives)
    assert float(to_table[0]) > 0.99
    assert float(to_table[1]) < 0.85 * float(to_table[0]) - 0.5
    # The cone itself still matches "yellow cone" clearly, and unrelated text nothing.
    assert float(lerf_relevancy(phi[1:], encoder.encode_text(["yellow cone"])[0], negatives)[0]) > 0.95
    assert float(lerf_relevancy(phi, encoder.encode_text(["a banana"])[0], negatives).max()) < 0.1


def test_concepts_fold_plurals_synonyms_and_articles() -> None:
    assert text_concepts("The red balls") == {"red": COLOUR_WEIGHT, "ball": 1.0}
    assert text_concepts("a crimson sphere") == text_concepts("red ball")
    assert text_concepts("green cubes") == {"green": COLOUR_WEIGHT, "box": 1.0}
    assert text_concepts("coffee mug") == {"coffee": 1.0, "mug": 1.0}  # unknown words are concepts of their own


def test_words_of_unlisted_categories_compose_too() -> None:
    # A scene whose categories the synonym table does not know: a shared word still relates texts.
    encoder = OracleTextEncoder(["coffee mug", "book"], 64, 3)
    assert _cos(encoder, "mug", "coffee mug") == pytest.approx(
        float(concept_vector("mug", 3) @ concept_vector("coffee mug", 3)), abs=1e-6
    )
    similarity = _cos(encoder, "mug", "coffee mug")
    assert similarity > MIN_SIMILARITY
    # Toward "book" only through the two categories' own (random) overlap: s × cos(coffee mug, book).
    assert _cos(encoder, "mug", "book") == pytest.approx(similarity * _cos(encoder, "coffee mug", "book"), abs=1e-6)
