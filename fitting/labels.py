"""Segmentation label conventions and their mapping onto the classes DIG fits.

DIG fits three classes (and background): ``body`` (skin, face, shoes, socks — the person's
surface that no modelled garment covers), ``upper`` (upper-body garment) and ``lower``
(lower-body garment). Labels the models cannot represent are ``unknown``: their pixels are
left out of the loss and of the scores (neither inside nor outside any class), so a hat,
long hair over the shoulders or a hand holding a bag does not pull the body out of shape.

| source label | CIHP / LIP | ATR | → DIG class |
|---|---|---|---|
| upper-clothes, coat | 5, 7 | 4 | upper |
| pants, skirt | 9, 12 | 5, 6 | lower |
| dress | 6 | 7 | upper (a dress is fitted with the upper-garment model; scores leave it out) |
| jumpsuits (LIP) / torso-skin (CIHP) | 10 | — | body |
| face, arms, legs, shoes, socks | 8, 13–19 | 9–15 | body |
| hat, hair, glove, sunglasses, scarf | 1, 2, 3, 4, 11 | 1, 2, 3, 17 | unknown |
| belt, bag | — | 8, 16 | unknown |
| background | 0 | 0 | background |

``simple`` maps are already 0 background, 1 body, 2 upper, 3 lower (255: unknown).

Label maps are read as palette or grey PNGs of ids, or as the colour visualisation that
SCHP / CIHP-PGN write: the PASCAL VOC palette (:func:`voc_palette`), colour k meaning id k.
"""
from __future__ import annotations

import numpy as np

DIG_CLASSES = ("body", "upper", "lower")  # render channels 0, 1, 2; label-map values 1, 2, 3
BACKGROUND, BODY, UPPER, LOWER = 0, 1, 2, 3
UNKNOWN = 255  # DIG label of pixels no model represents: ignored by the loss and the scores

CIHP_NAMES = ("background", "hat", "hair", "glove", "sunglasses", "upper-clothes", "dress", "coat", "socks",
              "pants", "torso-skin", "scarf", "skirt", "face", "left-arm", "right-arm", "left-leg", "right-leg",
              "left-shoe", "right-shoe")
ATR_NAMES = ("background", "hat", "hair", "sunglasses", "upper-clothes", "skirt", "pants", "dress", "belt",
             "left-shoe", "right-shoe", "face", "left-leg", "right-leg", "left-arm", "right-arm", "bag", "scarf")

_CIHP = {5: UPPER, 7: UPPER, 6: UPPER, 9: LOWER, 12: LOWER, 1: UNKNOWN, 2: UNKNOWN, 3: UNKNOWN, 4: UNKNOWN,
         11: UNKNOWN}
_ATR = {4: UPPER, 7: UPPER, 5: LOWER, 6: LOWER, 1: UNKNOWN, 2: UNKNOWN, 3: UNKNOWN, 8: UNKNOWN, 16: UNKNOWN,
        17: UNKNOWN}

CONVENTIONS = {
    # name: (number of labels, mapping of the labels that are not body; every other non-zero label is body)
    "cihp": (len(CIHP_NAMES), _CIHP),
    "lip": (len(CIHP_NAMES), _CIHP),   # LIP uses CIHP's ids (10 is "jumpsuits" there: body)
    "atr": (len(ATR_NAMES), _ATR),
    "simple": (4, {2: UPPER, 3: LOWER}),
}
# source ids of a dress (mapped to upper, left out of the scores) and of the head (seeds of the
# split of a label map into people: :mod:`fitting.people`)
DRESS_IDS = {"cihp": (6,), "lip": (6,), "atr": (7,), "simple": ()}
HEAD_IDS = {"cihp": (1, 2, 13), "lip": (1, 2, 13), "atr": (1, 2, 11), "simple": ()}  # hat, hair, face


def voc_palette(n: int = 256) -> np.ndarray:
    """(n, 3) uint8 PASCAL VOC colour map (id k → colour k; the palette SCHP and CIHP-PGN draw)."""
    pal = np.zeros((n, 3), np.uint8)
    for k in range(n):
        c, r, g, b = k, 0, 0, 0
        for j in range(8):
            r |= ((c >> 0) & 1) << (7 - j)
            g |= ((c >> 1) & 1) << (7 - j)
            b |= ((c >> 2) & 1) << (7 - j)
            c >>= 3
        pal[k] = (r, g, b)
    return pal


def decode_palette_colours(rgb: np.ndarray, convention: str, source: str = "label map") -> np.ndarray:
    """(H, W, 3) colour visualisation in the VOC palette → (H, W) label ids of ``convention``.

    Raises:
        ValueError: naming ``source`` and the first colour outside the convention's palette.
    """
    n = num_labels(convention)
    pal = voc_palette(n).astype(np.int64)
    code = (rgb[..., 0].astype(np.int64) << 16) | (rgb[..., 1].astype(np.int64) << 8) | rgb[..., 2]
    keys = (pal[:, 0] << 16) | (pal[:, 1] << 8) | pal[:, 2]
    order = np.argsort(keys)
    pos = np.clip(np.searchsorted(keys[order], code), 0, n - 1)
    ids = order[pos]
    bad = keys[ids] != code
    if bad.any():
        y, x = np.argwhere(bad)[0]
        r, g, b = (int(v) for v in rgb[y, x])
        raise ValueError(f"{source}: colour ({r}, {g}, {b}) at pixel ({x}, {y}) is not in the {convention!r} "
                         f"VOC palette (ids 0..{n - 1}); pass the right --labels or the parser's id map")
    return ids.astype(np.uint8)


def num_labels(convention: str) -> int:
    if convention not in CONVENTIONS:
        raise ValueError(f"Unknown label convention {convention!r}. Expected one of {', '.join(CONVENTIONS)}")
    return CONVENTIONS[convention][0]


def mapping_table(convention: str) -> np.ndarray:
    """(num_labels,) uint8 lookup table: source label → DIG label (0 bg, 1 body, 2 upper, 3 lower,
    255 unknown)."""
    n = num_labels(convention)
    table = np.full(n, BODY, dtype=np.uint8)
    table[0] = BACKGROUND
    for src, dst in CONVENTIONS[convention][1].items():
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
    if convention == "simple" and (lab == UNKNOWN).any():  # simple maps may mark unknown pixels 255
        unknown = lab == UNKNOWN
        out = to_dig_labels(np.where(unknown, 0, lab), convention, source)
        out[unknown] = UNKNOWN
        return out
    if lab.size and (lab.min() < 0 or lab.max() >= len(table)):
        raise ValueError(f"{source}: values {int(lab.min())}..{int(lab.max())} are outside the {convention!r} "
                         f"convention (0..{len(table) - 1}); pass the right --labels")
    return table[lab.astype(np.int64)]


def one_hot(dig_labels: np.ndarray) -> np.ndarray:
    """(H, W) DIG labels → (H, W, 3) float32 masks of body, upper, lower."""
    return np.stack([(dig_labels == c).astype(np.float32) for c in (BODY, UPPER, LOWER)], axis=-1)


def known_mask(dig_labels: np.ndarray) -> np.ndarray:
    """(H, W) float32: 1 where the DIG label map says something (background or a class), 0 where
    it is unknown."""
    return (dig_labels != UNKNOWN).astype(np.float32)
