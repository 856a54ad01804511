"""Varied English sentences from a small word-list grammar of our own (no copied corpora).

``sentence(rng)`` draws one sentence; ``sentences(n, seed)`` draws ``n`` distinct sentences,
deterministically from the seed. The word lists are split into two disjoint halves
(``vocabulary="train"`` / ``"heldout"``) so that a benchmark can test on sentences whose content
words never occur in training. Every list is rich in bilabials (p, b, m), labiodentals (f, v),
rounded (oo, w, sh) and open (ah, a) vowels, so that every sentence exercises the visible visemes.
"""

from __future__ import annotations

import numpy as np

from scantalk.errors import ConfigError

_NAMES = ("Bob", "Mary", "Paula", "Fiona", "Victor", "Maya", "Ben", "Olivia", "Walter", "Sophie", "Oscar",
          "Amber", "Philip", "Bella", "Martin", "Vera", "Peter", "Molly", "Frank", "June", "Hugo", "Emma",
          "Bruno", "Wanda", "Omar", "Pam", "Felix", "Ruth", "Max", "Nora")
_NOUNS = ("map", "boat", "apple", "window", "puppy", "mountain", "book", "shoe", "bottle", "moon", "father",
          "mother", "box", "fish", "violin", "farmer", "pumpkin", "umbrella", "robot", "market", "balloon",
          "pebble", "mirror", "bridge", "forest", "coffee", "plumber", "wagon", "pillow", "beach", "museum",
          "frog", "oven", "butterfly", "valley", "ship", "bubble", "movie", "garden", "photo", "piano", "wolf",
          "tomato", "whistle", "feather", "motor", "village", "rope", "bamboo", "office", "sofa", "pool",
          "basket", "carpet", "vase", "shovel", "blanket", "mouse", "engine", "jacket")
_ADJECTIVES = ("big", "small", "warm", "blue", "brave", "purple", "heavy", "smooth", "famous", "bright",
               "old", "empty", "polite", "funny", "wooden", "shiny", "muddy", "awful", "happy", "proud",
               "pale", "fluffy", "broken", "modern", "rough", "calm", "bumpy", "vivid", "humble", "foolish",
               "soft", "wobbly", "enormous", "bitter", "frozen", "lovely")
_VERBS = ("bought", "moved", "found", "pushed", "painted", "opened", "borrowed", "fixed", "wanted", "followed",
          "washed", "dropped", "carried", "loved", "visited", "approved", "mopped", "photographed", "ordered",
          "pulled", "passed", "bumped", "boiled", "folded", "wrapped", "filmed", "polished", "watched",
          "remembered", "shared", "observed", "improved", "forgot", "delivered", "measured", "poured")
_ADVERBS = ("quickly", "maybe", "slowly", "happily", "often", "proudly", "barely", "warmly", "boldly",
            "vaguely", "very calmly", "finally", "almost", "wisely", "playfully", "openly")
_PLACES = ("by the pool", "over the bridge", "on the beach", "in the museum", "at the market",
           "behind the barn", "beneath the moon", "across the valley", "under the umbrella", "from the ship",
           "near the window", "by the big oak", "in the warm room", "on a foggy morning", "before lunch",
           "after the movie", "above the harbour", "inside the office", "with a smile", "for a few minutes",
           "at half past five", "on Monday", "around the fountain", "by the old wall")
_QUESTION_STARTS = ("Why would", "How could", "Where did", "When will", "Who made", "What if", "Would", "Could")
_CONNECTIVES = ("and", "but", "so", "while", "because", "before", "after")


def _split(words: tuple[str, ...], vocabulary: str) -> tuple[str, ...]:
    if vocabulary == "all":
        return words
    if vocabulary == "train":
        return words[0::2] + words[1::4]
    if vocabulary == "heldout":
        return words[3::4]
    raise ConfigError(f"sentences: vocabulary must be 'all', 'train' or 'heldout', got {vocabulary!r}")


class Grammar:
    """A word-list grammar; ``vocabulary`` selects which half of the content words it uses."""

    def __init__(self, vocabulary: str = "all") -> None:
        self.vocabulary = vocabulary
        self.names = _split(_NAMES, vocabulary)
        self.nouns = _split(_NOUNS, vocabulary)
        self.adjectives = _split(_ADJECTIVES, vocabulary)
        self.verbs = _split(_VERBS, vocabulary)
        self.adverbs = _ADVERBS
        self.places = _PLACES

    def _pick(self, rng: np.random.Generator, words: tuple[str, ...]) -> str:
        return words[int(rng.integers(len(words)))]

    def _noun_phrase(self, rng: np.random.Generator) -> str:
        r = rng.random()
        if r < 0.25:
            return self._pick(rng, self.names)
        det = self._pick(rng, ("the", "a", "my", "her", "his", "our", "every", "one", "that"))
        noun = self._pick(rng, self.nouns)
        if det == "a" and noun[0] in "aeiou":
            det = "an"
        if rng.random() < 0.55:
            adj = self._pick(rng, self.adjectives)
            if det in ("a", "an"):
                det = "an" if adj[0] in "aeiou" else "a"
            return f"{det} {adj} {noun}"
        return f"{det} {noun}"

    def _clause(self, rng: np.random.Generator) -> str:
        parts = [self._noun_phrase(rng)]
        if rng.random() < 0.25:
            parts.append(self._pick(rng, self.adverbs))
        parts.append(self._pick(rng, self.verbs))
        parts.append(self._noun_phrase(rng))
        if rng.random() < 0.6:
            parts.append(self._pick(rng, self.places))
        return " ".join(parts)

    def sentence(self, rng: np.random.Generator) -> str:
        """One sentence (capitalised, with final punctuation), drawn from ``rng``."""
        r = rng.random()
        if r < 0.15:
            start = self._pick(rng, _QUESTION_STARTS)
            body = f"{start} {self._noun_phrase(rng)} {self._pick(rng, ('move', 'open', 'paint', 'fix', 'push', 'love', 'buy', 'follow'))} {self._noun_phrase(rng)}"
            if rng.random() < 0.5:
                body += " " + self._pick(rng, self.places)
            text = body + "?"
        elif r < 0.45:
            conn = self._pick(rng, _CONNECTIVES)
            text = f"{self._clause(rng)}, {conn} {self._clause(rng)}."
        elif r < 0.55:
            text = f"{self._clause(rng)}!"
        else:
            text = f"{self._clause(rng)}."
        return text[0].upper() + text[1:]


def sentences(n: int, seed: int = 0, *, vocabulary: str = "all", exclude: set[str] | None = None) -> list[str]:
    """``n`` distinct sentences drawn deterministically from ``seed``.

    Args:
        n: how many sentences.
        seed: seed of ``numpy.random.default_rng``.
        vocabulary: ``"all"``, ``"train"`` or ``"heldout"`` (disjoint content words from ``"train"``).
        exclude: sentences not to return (e.g. the training sentences when drawing test ones).
    """
    if n < 0:
        raise ConfigError(f"sentences: n must be >= 0, got {n}")
    grammar = Grammar(vocabulary)
    rng = np.random.default_rng(seed)
    out: list[str] = []
    seen = set(exclude or ())
    attempts = 0
    while len(out) < n:
        s = grammar.sentence(rng)
        attempts += 1
        if s not in seen:
            seen.add(s)
            out.append(s)
        if attempts > 100 * (n + 10):
            raise ConfigError(f"sentences: cannot draw {n} distinct sentences from vocabulary {vocabulary!r}")
    return out
