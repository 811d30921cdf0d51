"""Prompts that name the object to grasp (thesis 5.2.2): "verb article [colour] [shape]".

The verb is one of grasp, pick up, take; the article is there for a whole sentence and dropped
before encoding. The shape is named in 80 % of prompts, else the placeholder "object", and then
the colour is always named; when the shape is named, the colour is too in 80 % of prompts. So a
prompt names the colour in 0.8 * 0.8 + 0.2 = 84 % of cases and the shape in 80 %. Each
demonstration gets its own prompt, drawn from (seed, scene, demonstration): the same for a scene
whatever order scenes are read in. The colour words are the prism palette's own names
(scenarios.prisms.PALETTE, recorded per object in the scene record), so every colour a scene uses
has a name a prompt can say.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

VERBS = ("grasp", "pick up", "take")
P_SHAPE = 0.8  # prompts that name the shape
P_COLOUR_WITH_SHAPE = 0.8  # of those, the ones that also name the colour
PLACEHOLDER = "object"


def shape_words(shape: str) -> str:
    """How a prompt says a shape: "block-ring" -> "block ring"; "L-shape" stays."""
    return shape.replace("block-ring", "block ring")


def indefinite_article(word: str) -> str:
    """'an' before a vowel sound ("an orange", "an object", "an L-shape"), else 'a' ("a U-shape")."""
    return "an" if word[:1].lower() in "aeio" or word.startswith("L-") else "a"


@dataclass(frozen=True)
class Prompt:
    object: int  # index of the prompted object in the scene record's objects
    verb: str
    article: str  # "the", "a" or "an"
    colour: str | None  # None: the colour is not named
    shape: str | None  # None: the placeholder "object"

    @property
    def noun_phrase(self) -> str:
        return " ".join(w for w in (self.colour, shape_words(self.shape) if self.shape else PLACEHOLDER) if w)

    @property
    def text(self) -> str:
        """The whole sentence, e.g. "pick up the red L-shape"."""
        return f"{self.verb} {self.article} {self.noun_phrase}"

    @property
    def query(self) -> str:
        """What CLIP's text encoder is given: the sentence without its article (as `strip_article`
        makes a user's prompt)."""
        return strip_article(self.text)

    def to_record(self) -> dict:
        return {**asdict(self), "text": self.text}

    @classmethod
    def from_record(cls, rec: dict) -> Prompt:
        return cls(int(rec["object"]), str(rec["verb"]), str(rec["article"]), rec.get("colour"), rec.get("shape"))


def strip_article(text: str) -> str:
    """A user's prompt as CLIP is given it: lower case, single spaces, without "the", "a", "an"."""
    return " ".join(w for w in text.lower().split() if w not in ("the", "a", "an"))


def draw_prompt(obj: dict, object_index: int, rng: np.random.Generator) -> Prompt:
    """A prompt for the object `obj`: a scene record's prism entry (its "prism" holds "shape" and
    "colour"; a bare {"shape", "colour"} also does). YCB objects have no colour word: not prompted."""
    obj = obj.get("prism", obj)
    if "shape" not in obj or "colour" not in obj:
        raise ValueError("prompts name prismatic objects (their shape and colour); this object has neither")
    named_shape = rng.random() < P_SHAPE
    named_colour = bool(rng.random() < P_COLOUR_WITH_SHAPE) if named_shape else True
    verb = VERBS[int(rng.integers(len(VERBS)))]
    colour = str(obj["colour"]) if named_colour else None
    shape = str(obj["shape"]) if named_shape else None
    first = colour or (shape_words(shape) if shape else PLACEHOLDER)
    article = "the" if rng.random() < 0.5 else indefinite_article(first)
    return Prompt(object_index, verb, article, colour, shape)


def demonstration_prompts(record: dict, seed: int) -> list[Prompt]:
    """One prompt per demonstration of a scene record, naming the object it grasps."""
    scene = int(record.get("scene_index", 0))
    out = []
    for k, demo in enumerate(record.get("demos", [])):
        index = int(demo["object"])
        rng = np.random.default_rng([seed, scene, k])
        out.append(draw_prompt(record["objects"][index], index, rng))
    return out
