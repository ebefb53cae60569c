"""Segmentation label conventions and their mapping onto the classes DIG fits.

DIG fits three classes (and background): ``body`` (skin, face, hair, shoes, socks,
gloves, accessories — everything of the person that is not a modelled garment),
``upper`` (upper-body garment) and ``lower`` (lower-body garment).

| source label | CIHP / LIP | ATR | → DIG class |
|---|---|---|---|
| upper-clothes, coat | 5, 7 | 4 | upper |
| pants, skirt | 9, 12 | 5, 6 | lower |
| dress | 6 | 7 | upper (a dress is fitted with the upper-garment model; documented limitation) |
| jumpsuits (LIP) / torso-skin (CIHP) | 10 | — | body |
| hat, hair, glove, sunglasses, socks, scarf, face, arms, legs, shoes, bag, belt | others | others | body |
| background | 0 | 0 | background |

``simple`` maps are already 0 background, 1 body, 2 upper, 3 lower.
"""
from __future__ import annotations

import numpy as np

DIG_CLASSES = ("body", "upper", "lower")  # render channels 0, 1, 2; label-map values 1, 2, 3
BACKGROUND, BODY, UPPER, LOWER = 0, 1, 2, 3

CIHP_NAMES = ("background", "hat", "hair", "glove", "sunglasses", "upper-clothes", "dress", "coat", "socks",
              "pants", "torso-skin", "scarf", "skirt", "face", "left-arm", "right-arm", "left-leg", "right-leg",
              "left-shoe", "right-shoe")
ATR_NAMES = ("background", "hat", "hair", "sunglasses", "upper-clothes", "skirt", "pants", "dress", "belt",
             "left-shoe", "right-shoe", "face", "left-leg", "right-leg", "left-arm", "right-arm", "bag", "scarf")

_CIHP = {5: UPPER, 7: UPPER, 6: UPPER, 9: LOWER, 12: LOWER}
_ATR = {4: UPPER, 7: UPPER, 5: LOWER, 6: LOWER}

CONVENTIONS = {
    # name: (number of labels, garment mapping; every other non-zero label is body)
    "cihp": (len(CIHP_NAMES), _CIHP),
    "lip": (len(CIHP_NAMES), _CIHP),   # LIP uses CIHP's ids (10 is "jumpsuits" there: body)
    "atr": (len(ATR_NAMES), _ATR),
    "simple": (4, {2: UPPER, 3: LOWER}),
}


def mapping_table(convention: str) -> np.ndarray:
    """(num_labels,) uint8 lookup table: source label → DIG label (0 bg, 1 body, 2 upper, 3 lower)."""
    if convention not in CONVENTIONS:
        raise ValueError(f"Unknown label convention {convention!r}. Expected one of {', '.join(CONVENTIONS)}")
    n, garments = CONVENTIONS[convention]
    table = np.full(n, BODY, dtype=np.uint8)
    table[0] = BACKGROUND
    for src, dst in garments.items():
        table[src] = dst
    return table


def to_dig_labels(labels: np.ndarray, convention: str, source: str = "label map") -> np.ndarray:
    """Map an (H, W) integer label map onto DIG labels.

    Raises:
        ValueError: naming ``source`` when a value is outside the convention.
    """
    table = mapping_table(convention)
    lab = np.asarray(labels)
    if lab.ndim != 2:
        raise ValueError(f"{source}: a label map must be one channel (H, W), got shape {lab.shape}")
    if lab.size and (lab.min() < 0 or lab.max() >= len(table)):
        raise ValueError(f"{source}: values {int(lab.min())}..{int(lab.max())} are outside the {convention!r} "
                         f"convention (0..{len(table) - 1}); pass the right --labels")
    return table[lab.astype(np.int64)]


def one_hot(dig_labels: np.ndarray) -> np.ndarray:
    """(H, W) DIG labels → (H, W, 3) float32 masks of body, upper, lower."""
    return np.stack([(dig_labels == c).astype(np.float32) for c in (BODY, UPPER, LOWER)], axis=-1)
