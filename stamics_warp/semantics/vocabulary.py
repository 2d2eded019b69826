"""ImageNet-1k classes folded into indoor words, and the query terms of each word.

Imports no torch at module level, so that a text query on a finished run answers without it.
"""
from __future__ import annotations

import re
from functools import lru_cache
from importlib import resources

import numpy as np

#: Indoor words and the ImageNet-1k classes that fold into each (ImageNet's names as in
#: imagenet_classes.txt beside this module). A class listed nowhere keeps its own name as its word.
VOCABULARY: dict[str, tuple[str, ...]] = {
    "monitor": ("monitor", "screen", "desktop computer", "television", "home theater"),
    "laptop": ("laptop", "notebook", "hand-held computer"),
    "keyboard": ("computer keyboard", "typewriter keyboard", "space bar"),
    "mouse": ("mouse",),
    "desk": ("desk",),
    "table": ("dining table", "pool table"),
    "chair": ("folding chair", "rocking chair", "barber chair", "throne"),
    "sofa": ("studio couch",),
    "bed": ("four-poster", "quilt"),
    "crib": ("crib", "cradle", "bassinet"),
    "pillow": ("pillow",),
    "cabinet": ("chiffonier", "china cabinet", "medicine chest", "file", "wardrobe", "chest", "entertainment center"),
    "bookshelf": ("bookcase",),
    "book": ("book jacket", "comic book", "binder"),
    "lamp": ("table lamp", "lampshade", "spotlight"),
    "cup": ("coffee mug", "cup", "beer glass", "goblet"),
    "bottle": ("water bottle", "pop bottle", "wine bottle", "beer bottle", "pill bottle", "water jug", "whiskey jug"),
    "plant": ("pot", "vase"),
    "window": ("window shade", "window screen"),
    "door": ("sliding door", "shoji"),
    "curtain": ("theater curtain", "shower curtain"),
    "rug": ("prayer rug", "doormat"),
    "trash can": ("ashcan",),
    "box": ("carton", "crate", "packet"),
    "bag": ("backpack", "purse", "plastic bag", "mailbag"),
    "phone": ("cellular telephone", "dial telephone", "pay-phone"),
    "printer": ("printer", "photocopier"),
    "speaker": ("loudspeaker",),
    "fan": ("electric fan",),
    "heater": ("space heater", "radiator"),
    "clock": ("wall clock", "analog clock", "digital clock"),
    "sink": ("washbasin",),
    "toilet": ("toilet seat",),
    "bathtub": ("bathtub", "tub"),
    "towel": ("bath towel", "paper towel"),
    "refrigerator": ("refrigerator",),
    "microwave": ("microwave",),
    "stove": ("stove",),
    "remote": ("remote control",),
    "projector": ("projector",),
    "ball": ("soccer ball", "basketball", "volleyball", "tennis ball", "ping-pong ball", "golf ball", "rugby ball",
             "croquet ball", "baseball"),
}

#: Query terms that mean an indoor word (the word itself always does).
SYNONYMS: dict[str, tuple[str, ...]] = {
    "monitor": ("screen", "display", "computer screen", "tv", "television", "computer"),
    "keyboard": ("keys", "computer keyboard"),
    "sofa": ("couch", "settee"),
    "trash can": ("bin", "garbage can", "dustbin", "wastebasket", "trash"),
    "cabinet": ("cupboard", "dresser", "drawer", "drawers"),
    "bookshelf": ("bookcase", "shelf", "shelves"),
    "plant": ("flowerpot", "pot", "vase"),
    "cup": ("mug", "glass"),
    "table": ("dining table",),
    "phone": ("telephone", "cellphone", "mobile"),
    "lamp": ("light",),
    "laptop": ("notebook",),
    "rug": ("carpet", "mat"),
    "heater": ("radiator",),
}

IMAGENET_CLASSES_FILE = "imagenet_classes.txt"


@lru_cache(maxsize=1)
def imagenet_classes() -> tuple[str, ...]:
    """The 1000 ImageNet-1k class names, in the classifier's output order."""
    text = resources.files("stamics_warp.semantics").joinpath(IMAGENET_CLASSES_FILE).read_text(encoding="utf-8")
    names = tuple(line.strip() for line in text.splitlines() if line.strip() and not line.startswith("#"))
    if len(names) != 1000:
        raise RuntimeError(f"stamics_warp/semantics/{IMAGENET_CLASSES_FILE} lists {len(names)} classes, expected 1000")
    return names


def normalise_term(text: str) -> str:
    """Lower case, single spaces, underscores as spaces, a plural 's' dropped ('Keyboards' -> 'keyboard')."""
    t = re.sub(r"[\s_]+", " ", text.strip().lower())
    if len(t) > 3 and t.endswith("s") and not t.endswith("ss"):
        t = t[:-1]
    return t


class Vocabulary:
    """ImageNet classes folded into indoor words, and the query terms of each word.

    Args:
        classes: the classifier's class names (default: ImageNet-1k's).
        vocabulary: word -> the classes it gathers (default VOCABULARY).
        synonyms: word -> other terms that mean it (default SYNONYMS).
    """

    def __init__(self, classes: tuple[str, ...] | None = None, vocabulary: dict[str, tuple[str, ...]] | None = None,
                 synonyms: dict[str, tuple[str, ...]] | None = None) -> None:
        self.classes = tuple(classes if classes is not None else imagenet_classes())
        vocabulary = VOCABULARY if vocabulary is None else vocabulary
        index = {c: k for k, c in enumerate(self.classes)}
        word_of = list(self.classes)
        for word, members in vocabulary.items():
            for c in members:
                if c not in index:
                    raise ValueError(f"vocabulary word {word!r}: {c!r} is not a class of the classifier")
                word_of[index[c]] = word
        self.word_of_class = tuple(word_of)  # [K]
        self.words = tuple(dict.fromkeys(word_of))  # unique, first-seen order
        wid = {w: j for j, w in enumerate(self.words)}
        self.fold_index = np.array([wid[w] for w in word_of], dtype=np.int64)  # [K] class -> word index
        self.indoor_mask = np.array([w in vocabulary for w in self.words])  # [W] the vocabulary's own words
        self.terms: dict[str, str] = {}
        for word in self.words:
            self.terms.setdefault(normalise_term(word), word)
        for c, word in zip(self.classes, word_of):  # ImageNet's own names lead to their word
            self.terms.setdefault(normalise_term(c), word)
        for word, alts in (SYNONYMS if synonyms is None else synonyms).items():
            for a in alts:
                self.terms.setdefault(normalise_term(a), word)

    def fold(self, probs):
        """Class probabilities [..., K] -> word probabilities [..., W] (sums over each word's classes).

        Args:
            probs: a torch tensor (torch is imported only here: text queries run without it).
        """
        import torch

        out = torch.zeros((*probs.shape[:-1], len(self.words)), dtype=probs.dtype)
        return out.index_add_(probs.ndim - 1, torch.from_numpy(self.fold_index), probs)

    @property
    def indoor(self):
        """[W] bool torch tensor: which words are the vocabulary's own (not ImageNet leftovers)."""
        import torch

        return torch.from_numpy(self.indoor_mask)

    def words_for(self, query: str) -> list[str]:
        """The words a query term means: its exact term, else every word whose name or a term of
        which contains it as a whole word ('keyboard' -> keyboard; 'ball' -> ball)."""
        q = normalise_term(query)
        if not q:
            return []
        if q in self.terms:
            return [self.terms[q]]
        pattern = re.compile(rf"\b{re.escape(q)}\b")
        return list(dict.fromkeys(w for t, w in self.terms.items() if pattern.search(t)))
