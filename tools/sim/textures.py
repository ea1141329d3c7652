"""Procedural surface textures for the simulated world (albedo images, deterministic given a seed).

Every texture is an RGB image in surface coordinates: column ``j`` is ``u = (j + 0.5) * texel_m``
metres along the surface's right axis, row ``i`` is ``v = (i + 0.5) * texel_m`` metres along its
down axis (``tools.sim.world.Surface``), so an image reads upright when seen from the front.
Values are float32 in [0, 255].

Design rules (a visual odometry must find and match features everywhere it looks):
- multi-scale detail (structures from ~0.5 m down to a few texels) so corners exist at viewing
  distances 0.5-6 m;
- strong contrast (grey-level standard deviation of each texture well above 30);
- nothing periodic without per-element randomness (bricks, tiles and planks each get their own
  colour, size jitter and noise), so patterns do not alias in feature matching.

The generator for a kind is ``TEXTURES[kind](h, w, texel_m, rng)``; :func:`make_texture` is the
entry point used by the world builder.
"""

from __future__ import annotations

import string
from collections.abc import Callable

import cv2
import numpy as np

__all__ = ["TEXTURES", "TEXEL_M", "make_texture", "value_noise", "fbm", "grey"]

#: Texel size (m) per surface kind; finer for small, detailed things (posters with text).
TEXEL_M: dict[str, float] = {
    "floor": 0.005, "ceiling": 0.006, "brick": 0.005, "wallpaper": 0.005, "blockwork": 0.005,
    "wood": 0.004, "fabric": 0.004, "metal": 0.004, "paper": 0.004, "plastic": 0.004,
    "concrete": 0.004, "poster": 0.0025, "picture": 0.003, "door": 0.004, "whiteboard": 0.003,
    "corkboard": 0.003, "frame": 0.004,
}

_F32 = np.float32


# --------------------------------------------------------------------------------------------
# Noise primitives
# --------------------------------------------------------------------------------------------
def value_noise(h: int, w: int, cell_px_v: float, cell_px_u: float, rng: np.random.Generator) -> np.ndarray:
    """Smooth random field (h, w), zero mean, unit std, correlation length ~``cell_px`` texels.

    A Gaussian random grid with one node per cell, upsampled bicubically; cells below 1.5 texels
    give white noise.
    """
    gh = max(2, int(np.ceil(h / max(cell_px_v, 1.0))) + 1)
    gw = max(2, int(np.ceil(w / max(cell_px_u, 1.0))) + 1)
    g = rng.standard_normal((gh, gw)).astype(_F32)
    if cell_px_v < 1.5 and cell_px_u < 1.5:
        out = g[:h, :w] if (gh >= h and gw >= w) else rng.standard_normal((h, w)).astype(_F32)
    else:
        out = cv2.resize(g, (w, h), interpolation=cv2.INTER_CUBIC)
    s = float(out.std())
    return (out - out.mean()) / (s if s > 1e-6 else 1.0)


def fbm(h: int, w: int, texel_m: float, rng: np.random.Generator,
        scales_m=(0.6, 0.2, 0.06, 0.02, 0.008), gains=(1.0, 0.8, 0.6, 0.45, 0.35),
        aniso: float = 1.0) -> np.ndarray:
    """Sum of value-noise octaves with cell sizes ``scales_m`` (m), normalised to unit std.

    ``aniso`` > 1 stretches the noise along u (grain, brushed metal).
    """
    out = np.zeros((h, w), _F32)
    for s, g in zip(scales_m, gains):
        out += _F32(g) * value_noise(h, w, s / texel_m, s * aniso / texel_m, rng)
    sd = float(out.std())
    return out / (sd if sd > 1e-6 else 1.0)


def grey(rgb: np.ndarray) -> np.ndarray:
    """ITU-R 601 luma of an (..., 3) RGB array."""
    return rgb[..., 0] * 0.299 + rgb[..., 1] * 0.587 + rgb[..., 2] * 0.114


def _col(c) -> np.ndarray:
    return np.asarray(c, _F32).reshape(1, 1, 3)


def _rand_colour(rng: np.random.Generator, lo: float = 30, hi: float = 230) -> tuple[float, float, float]:
    return tuple(float(x) for x in rng.uniform(lo, hi, 3))


def _shade(img: np.ndarray, field: np.ndarray, amount: float) -> np.ndarray:
    """Multiply ``img`` (h, w, 3) by ``1 + amount * field``."""
    return img * (1.0 + _F32(amount) * field)[..., None]


def _random_text(rng: np.random.Generator, n: int) -> str:
    letters = string.ascii_uppercase + string.ascii_lowercase + string.digits
    words = []
    while sum(len(x) + 1 for x in words) < n:
        words.append("".join(rng.choice(list(letters), int(rng.integers(2, 9)))))
    return " ".join(words)[:n]


def _text_block(img: np.ndarray, rng: np.random.Generator, x0: int, y0: int, x1: int, y1: int,
                line_px: float, colour) -> None:
    """Fill the rectangle with lines of random text of line height ``line_px`` texels."""
    if x1 - x0 < 8 or y1 - y0 < 6 or line_px < 5:
        return
    h, w = img.shape[:2]
    x0, y0, x1, y1 = max(0, x0), max(0, y0), min(w, x1), min(h, y1)
    if x1 - x0 < 8 or y1 - y0 < 6:
        return
    mask = np.zeros((y1 - y0, x1 - x0), np.uint8)  # cv2.putText draws on 8-bit images only
    scale = line_px / 30.0
    thick = max(1, int(round(line_px / 12)))
    (tw, _), _ = cv2.getTextSize("M", cv2.FONT_HERSHEY_SIMPLEX, scale, thick)
    y = int(line_px)
    while y < y1 - y0:
        n = max(1, int((x1 - x0) / max(tw, 1) * rng.uniform(0.5, 1.0)))
        cv2.putText(mask, _random_text(rng, n), (0, y), cv2.FONT_HERSHEY_SIMPLEX, scale, 255,
                    thick, cv2.LINE_AA)
        y += int(line_px * rng.uniform(1.3, 1.8))
    a = (mask.astype(_F32) / 255.0)[..., None]
    img[y0:y1, x0:x1] = img[y0:y1, x0:x1] * (1 - a) + a * np.asarray(colour, _F32)


def _scatter_shapes(img: np.ndarray, rng: np.random.Generator, n: int, size_px: tuple[float, float],
                    palette=None, alpha: float = 1.0) -> None:
    """Random filled circles, rectangles, triangles and ellipses (non-periodic placement)."""
    h, w = img.shape[:2]
    layer = img.copy() if alpha < 1.0 else img
    for _ in range(n):
        c = palette[int(rng.integers(len(palette)))] if palette is not None else _rand_colour(rng)
        c = tuple(float(x) for x in c)
        x, y = int(rng.integers(0, w)), int(rng.integers(0, h))
        r = int(rng.uniform(*size_px))
        k = int(rng.integers(4))
        if k == 0:
            cv2.circle(layer, (x, y), max(r, 1), c, -1, cv2.LINE_AA)
        elif k == 1:
            cv2.rectangle(layer, (x, y), (x + int(r * rng.uniform(0.5, 2)), y + r), c, -1)
        elif k == 2:
            pts = np.array([[x, y], [x + int(rng.uniform(-r, r)), y + r], [x + r, y + int(rng.uniform(-r, r))]],
                           np.int32)
            cv2.fillPoly(layer, [pts], c, cv2.LINE_AA)
        else:
            cv2.ellipse(layer, (x, y), (max(r, 1), max(int(r * rng.uniform(0.3, 1)), 1)),
                        float(rng.uniform(0, 180)), 0, 360, c, -1, cv2.LINE_AA)
    if alpha < 1.0:
        img[:] = (1 - alpha) * img + alpha * layer


def _speckle(img: np.ndarray, rng: np.random.Generator, density: float, amp: float, radius_px=(0.5, 2.5)) -> None:
    """Add soft round dark/light dots (pores, flecks) in place: about ``density`` of the area is
    covered, radii spread over ``radius_px`` (texels), peak amplitude up to ``amp`` grey levels."""
    h, w = img.shape[:2]
    radii = np.geomspace(max(radius_px[0], 0.5), max(radius_px[1], 0.5), 3)
    for r in radii:
        n = int(density * h * w / (np.pi * r * r) / len(radii))
        if n == 0:
            continue
        imp = np.zeros((h, w), _F32)
        ys, xs = rng.integers(0, h, n), rng.integers(0, w, n)
        sg = rng.choice(np.array([-1.0, 1.0], _F32), n) * rng.uniform(0.4, 1.0, n).astype(_F32)
        np.add.at(imp, (ys, xs), sg * _F32(amp * 2 * np.pi * r * r))  # unit peak after the blur
        k = int(2 * np.ceil(3 * r) + 1)
        blob = cv2.GaussianBlur(imp, (k, k), float(r))
        img += blob[..., None]


# --------------------------------------------------------------------------------------------
# Materials
# --------------------------------------------------------------------------------------------
def _planks(h, w, texel, rng, base, plank_m=(0.1, 0.2), length_m=(0.8, 2.0), grain=0.22, tint=0.25):
    """Wooden boards running along u: per-board tint, board ends, dark seams, warped grain."""
    img = np.empty((h, w, 3), _F32)
    img[:] = _col(base)
    fine = fbm(h, w, texel, rng, scales_m=(0.05, 0.015, 0.006), gains=(1.0, 0.7, 0.5))
    warp = value_noise(h, w, 0.05 / texel, 0.6 / texel, rng)
    rows = np.arange(h, dtype=_F32)[:, None] * texel
    grain_f = np.sin(2 * np.pi * (rows / rng.uniform(0.006, 0.012) + 2.5 * warp)).astype(_F32)
    field = grain * grain_f + 0.12 * fine
    y = 0
    while y < h:
        ph = int(rng.uniform(*plank_m) / texel)
        x = -int(rng.uniform(0, length_m[1]) / texel)
        while x < w:
            pl = int(rng.uniform(*length_m) / texel)
            a, b = max(x, 0), min(x + pl, w)
            if b > a:
                t = 1.0 + rng.uniform(-tint, tint)
                hue = np.array([1.0, 1.0 + rng.uniform(-0.08, 0.08), 1.0 + rng.uniform(-0.15, 0.15)], _F32)
                img[y:y + ph, a:b] *= _F32(t) * hue
                img[y:y + ph, a:a + 2] *= 0.45
            x += pl
        img[y:y + 2] *= 0.4
        y += ph
    img = _shade(img, field, 1.0)
    # knots
    for _ in range(int(h * w * texel * texel / 0.08)):
        cy, cx = int(rng.integers(h)), int(rng.integers(w))
        ax = (int(rng.uniform(0.008, 0.02) / texel), int(rng.uniform(0.004, 0.012) / texel))
        cv2.ellipse(img, (cx, cy), ax, 0, 0, 360, tuple(float(c) * 0.45 for c in base), -1, cv2.LINE_AA)
    return img


def wood(h, w, texel, rng):
    base = (float(rng.uniform(140, 190)), float(rng.uniform(90, 125)), float(rng.uniform(50, 80)))
    return _planks(h, w, texel, rng, base, plank_m=(0.08, 0.25), length_m=(0.4, 1.5), grain=0.25, tint=0.3)


def floor(h, w, texel, rng):
    img = _planks(h, w, texel, rng, (175, 130, 85), plank_m=(0.12, 0.2), length_m=(0.6, 1.8), grain=0.2, tint=0.3)
    # scuffs and stains at several scales
    stain = fbm(h, w, texel, rng, scales_m=(1.0, 0.3, 0.1), gains=(1, 0.7, 0.5))
    img = _shade(img, np.clip(stain, -2, 2), 0.12)
    _speckle(img, rng, 0.01, 45.0, (0.5, 2.0))
    return img


def ceiling(h, w, texel, rng):
    """Suspended acoustic tiles (~0.6 m) with fissured speckle, dark T-bars, some lights and vents."""
    img = np.empty((h, w, 3), _F32)
    img[:] = _col((200, 198, 190))
    tile = 0.6 / texel
    fis = fbm(h, w, texel, rng, scales_m=(0.03, 0.01, 0.005), gains=(1.0, 0.8, 0.6))
    img = _shade(img, np.clip(fis, -2.5, 2.5), 0.18)
    big = fbm(h, w, texel, rng, scales_m=(1.5, 0.5), gains=(1, 0.6))
    ys = np.arange(0, h + tile, tile).astype(int)
    xs = np.arange(0, w + tile, tile).astype(int)
    for i in range(len(ys) - 1):
        for j in range(len(xs) - 1):
            y0, y1, x0, x1 = ys[i], min(ys[i + 1], h), xs[j], min(xs[j + 1], w)
            if y1 <= y0 or x1 <= x0:
                continue
            r = rng.random()
            sub = img[y0:y1, x0:x1]
            sub *= _F32(rng.uniform(0.8, 1.1))
            if r < 0.12:  # light panel with louvres
                sub[:] = 245
                n = int(rng.integers(3, 7))
                for k in range(1, n):
                    yy = int(k * (y1 - y0) / n)
                    sub[max(0, yy - 2):yy + 2] = 120
                cv2.rectangle(sub, (2, 2), (x1 - x0 - 3, y1 - y0 - 3), (150, 150, 150), 3)
            elif r < 0.2:  # vent: concentric squares
                for k in range(1, 6):
                    m = int(k * (min(y1 - y0, x1 - x0)) / 12)
                    cv2.rectangle(sub, (m, m), (x1 - x0 - m, y1 - y0 - m), (95, 95, 100), 2)
            elif r < 0.3:  # water stain
                cy, cx = int(rng.integers(y1 - y0)), int(rng.integers(x1 - x0))
                cv2.ellipse(sub, (cx, cy), (int(rng.uniform(10, 40)), int(rng.uniform(8, 30))),
                            float(rng.uniform(0, 180)), 0, 360, (150, 135, 100), -1, cv2.LINE_AA)
    img = _shade(img, np.clip(big, -2, 2), 0.08)
    _speckle(img, rng, 0.06, 70.0, (0.5, 1.8))
    bar = max(2, int(0.024 / texel))
    for y in ys:
        img[max(0, y - bar // 2):y + bar // 2 + 1] = (70, 72, 78)
    for x in xs:
        img[:, max(0, x - bar // 2):x + bar // 2 + 1] = (70, 72, 78)
    return img


def _skirting(img, texel, rng):
    """Dark skirting board along the bottom 0.1 m of a wall, and a lighter top edge line."""
    h = img.shape[0]
    k = int(0.1 / texel)
    img[h - k:] = _col((70, 55, 45)) * (1 + 0.1 * value_noise(k, img.shape[1], 3, 40, rng))[..., None]
    img[h - k:h - k + 2] = 200
    return img


def brick(h, w, texel, rng):
    """Running-bond brick with per-brick colour, jittered sizes, chipped edges and mortar noise."""
    mortar = np.empty((h, w, 3), _F32)
    mortar[:] = _col((185, 180, 170))
    mortar = _shade(mortar, fbm(h, w, texel, rng, scales_m=(0.02, 0.005), gains=(1, 1)), 0.12)
    img = mortar
    bh, bw, gap = 0.065 / texel, 0.215 / texel, max(2, int(0.01 / texel))
    y = 0.0
    row = 0
    while y < h:
        x = -(bw / 2 if row % 2 else 0) - rng.uniform(0, bw * 0.2)
        while x < w:
            ww = bw * rng.uniform(0.9, 1.1)
            x0, x1 = int(max(x, 0)), int(min(x + ww - gap, w))
            y0, y1 = int(y), int(min(y + bh - gap, h))
            if x1 > x0 and y1 > y0:
                c = np.array([rng.uniform(120, 200), rng.uniform(50, 95), rng.uniform(35, 70)], _F32)
                c *= _F32(rng.uniform(0.6, 1.2))
                img[y0:y1, x0:x1] = c
            x += ww
        y += bh
        row += 1
    f = fbm(h, w, texel, rng, scales_m=(0.08, 0.025, 0.008), gains=(0.6, 0.8, 0.7))
    img = _shade(img, np.clip(f, -2.5, 2.5), 0.15)
    _speckle(img, rng, 0.02, 40.0, (0.6, 2.0))
    return _skirting(img, texel, rng)


def wallpaper(h, w, texel, rng):
    """Two-tone wallpaper with scattered, non-periodic motifs over a mottled ground."""
    base = np.array(_rand_colour(rng, 150, 215), _F32)
    img = np.empty((h, w, 3), _F32)
    img[:] = base
    img = _shade(img, fbm(h, w, texel, rng), 0.12)
    pal = [tuple(base * rng.uniform(0.3, 0.6)), _rand_colour(rng, 40, 200), _rand_colour(rng, 40, 200)]
    n = int(h * w * texel * texel / 0.004)
    _scatter_shapes(img, rng, n, (0.015 / texel, 0.06 / texel), pal)
    _scatter_shapes(img, rng, n, (0.004 / texel, 0.012 / texel), pal)
    _speckle(img, rng, 0.01, 30.0)
    return _skirting(img, texel, rng)


def blockwork(h, w, texel, rng):
    """Painted concrete blocks (0.4 x 0.2 m, jittered) with rough surface, scribbles and marks."""
    img = np.empty((h, w, 3), _F32)
    paint = np.array(_rand_colour(rng, 140, 200), _F32)
    img[:] = paint
    img = _shade(img, fbm(h, w, texel, rng, scales_m=(0.2, 0.05, 0.015, 0.006), gains=(0.5, 0.6, 0.8, 1.0)), 0.2)
    bh, bw = 0.2 / texel, 0.4 / texel
    y, row = 0.0, 0
    dark = tuple(float(c) * 0.45 for c in paint)
    while y < h:
        cv2.line(img, (0, int(y)), (w, int(y)), dark, 3)
        x = -(bw / 2 if row % 2 else 0) + rng.uniform(-0.05, 0.05) * bw
        while x < w:
            cv2.line(img, (int(x), int(y)), (int(x), int(y + bh)), dark, 3)
            if rng.random() < 0.3:  # a block with a different shade
                rows = slice(int(y) + 2, int(y + bh) - 1)
                img[rows, max(int(x) + 2, 0):max(int(x + bw) - 1, 0)] *= _F32(rng.uniform(0.7, 1.2))
            x += bw * rng.uniform(0.95, 1.05)
        y += bh
        row += 1
    for _ in range(int(w * texel / 0.5)):  # marks, scribbles
        pts = np.cumsum(rng.normal(0, 0.02 / texel, (int(rng.integers(3, 12)), 2)), 0) + \
            [rng.uniform(0, w), rng.uniform(0, h)]
        colour = _rand_colour(rng, 20, 120)
        cv2.polylines(img, [pts.astype(np.int32)], False, colour, int(rng.integers(1, 4)), cv2.LINE_AA)
    _speckle(img, rng, 0.03, 45.0)
    return _skirting(img, texel, rng)


def fabric(h, w, texel, rng):
    """Upholstery: irregular plaid stripes over a woven texture, with blotches."""
    base = np.array(_rand_colour(rng, 60, 170), _F32)
    img = np.empty((h, w, 3), _F32)
    img[:] = base
    for axis in (0, 1):
        pos = 0.0
        n = h if axis == 0 else w
        while pos < n:
            width = rng.uniform(0.005, 0.06) / texel
            c = np.array(_rand_colour(rng, 20, 235), _F32)
            a, b = int(pos), int(min(pos + width, n))
            if axis == 0:
                img[a:b] = 0.5 * img[a:b] + 0.5 * c
            else:
                img[:, a:b] = 0.5 * img[:, a:b] + 0.5 * c
            pos += width + rng.uniform(0.01, 0.12) / texel
    weave = value_noise(h, w, 1.0, 1.0, rng)
    img = _shade(img, weave, 0.12)
    img = _shade(img, fbm(h, w, texel, rng, scales_m=(0.3, 0.08, 0.02), gains=(1, 0.7, 0.5)), 0.15)
    return img


def metal(h, w, texel, rng):
    """Painted/brushed metal panels (drawers) with seams, handles, labels and stickers."""
    base = np.array(_rand_colour(rng, 110, 175), _F32) * 0.5 + 70
    img = np.empty((h, w, 3), _F32)
    img[:] = base
    img = _shade(img, fbm(h, w, texel, rng, scales_m=(0.3, 0.06, 0.02, 0.008), aniso=8.0), 0.15)
    y = 0.0
    while y < h:
        dh = rng.uniform(0.15, 0.4) / texel
        yi = int(y)
        cv2.line(img, (0, yi), (w, yi), (35, 35, 40), 3)
        cx, cy = int(w / 2 + rng.uniform(-0.1, 0.1) * w), int(y + dh * 0.25)
        hw, hh = int(rng.uniform(0.06, 0.12) / texel), int(0.015 / texel)
        cv2.rectangle(img, (cx - hw, cy - hh), (cx + hw, cy + hh), (30, 30, 35), -1)
        cv2.rectangle(img, (cx - hw, cy - hh), (cx + hw, cy + hh), (200, 200, 205), 1)
        if rng.random() < 0.7:  # label holder with text
            lx, ly = int(rng.uniform(0.05, 0.6) * w), int(y + dh * 0.55)
            lw, lh = int(rng.uniform(0.06, 0.15) / texel), int(rng.uniform(0.03, 0.06) / texel)
            cv2.rectangle(img, (lx, ly), (lx + lw, ly + lh), (235, 235, 225), -1)
            _text_block(img, rng, lx + 2, ly, lx + lw - 2, ly + lh, max(lh / 2.5, 5), (20, 20, 20))
        y += dh
    _scatter_shapes(img, rng, int(h * w * texel * texel / 0.05) + 1, (0.02 / texel, 0.06 / texel))
    _speckle(img, rng, 0.02, 40.0)
    return img


def paper(h, w, texel, rng):
    """Cardboard: kraft brown with fibres, tape strips, printed labels and symbols."""
    img = np.empty((h, w, 3), _F32)
    img[:] = _col((175, 135, 90))
    img = _shade(img, fbm(h, w, texel, rng, aniso=3.0), 0.14)
    for _ in range(int(rng.integers(1, 3))):
        y0 = int(rng.uniform(0.1, 0.8) * h)
        img[y0:y0 + int(0.05 / texel)] = _col((205, 180, 130)) * _F32(rng.uniform(0.9, 1.1))
    for _ in range(int(h * w * texel * texel / 0.04) + 2):
        lx, ly = int(rng.uniform(0, 0.8) * w), int(rng.uniform(0, 0.8) * h)
        lw, lh = int(rng.uniform(0.08, 0.2) / texel), int(rng.uniform(0.05, 0.12) / texel)
        cv2.rectangle(img, (lx, ly), (lx + lw, ly + lh), (240, 240, 235), -1)
        _text_block(img, rng, lx + 3, ly, lx + lw - 3, ly + lh, rng.uniform(0.008, 0.02) / texel, (25, 25, 30))
    _scatter_shapes(img, rng, int(h * w * texel * texel / 0.03) + 2, (0.02 / texel, 0.07 / texel),
                    [(40, 30, 25), (160, 30, 30), (30, 60, 140)])
    _speckle(img, rng, 0.02, 35.0)
    return img


def plastic(h, w, texel, rng):
    """Moulded crate: saturated colour, jittered slots, ribs, scuffs and a label."""
    base = np.array([rng.uniform(30, 220), rng.uniform(30, 220), rng.uniform(30, 220)], _F32)
    img = np.empty((h, w, 3), _F32)
    img[:] = base
    img = _shade(img, fbm(h, w, texel, rng, scales_m=(0.2, 0.05, 0.01), gains=(1, 0.6, 0.4)), 0.1)
    sw, sh = 0.04 / texel, 0.12 / texel
    y = rng.uniform(0.02, 0.05) / texel
    while y < h - sh * 0.5:
        x = rng.uniform(0.02, 0.05) / texel
        while x < w - sw * 0.5:
            ww, hh = sw * rng.uniform(0.6, 1.4), sh * rng.uniform(0.5, 1.2)
            cv2.rectangle(img, (int(x), int(y)), (int(x + ww), int(y + hh)), (25, 25, 25), -1, cv2.LINE_AA)
            x += ww + rng.uniform(0.02, 0.05) / texel
        y += sh * 1.25 + rng.uniform(0.01, 0.05) / texel
    lx, ly = int(rng.uniform(0.1, 0.5) * w), int(rng.uniform(0.05, 0.3) * h)
    lw, lh = int(0.12 / texel), int(0.06 / texel)
    cv2.rectangle(img, (lx, ly), (lx + lw, ly + lh), (245, 245, 245), -1)
    _text_block(img, rng, lx + 2, ly, lx + lw - 2, ly + lh, 0.012 / texel, (10, 10, 10))
    _speckle(img, rng, 0.03, 50.0)
    return img


def concrete(h, w, texel, rng):
    """Cast concrete: multi-scale mottling, pores, formwork joints and stains."""
    img = np.empty((h, w, 3), _F32)
    img[:] = _col((150, 148, 142))
    img = _shade(img, np.clip(fbm(h, w, texel, rng, scales_m=(0.4, 0.1, 0.03, 0.01, 0.005),
                                  gains=(0.8, 0.8, 0.8, 0.7, 0.6)), -2.5, 2.5), 0.25)
    y = rng.uniform(0.2, 0.5) / texel
    while y < h:
        cv2.line(img, (0, int(y)), (w, int(y + rng.uniform(-3, 3))), (70, 70, 70), 2, cv2.LINE_AA)
        y += rng.uniform(0.3, 0.6) / texel
    _scatter_shapes(img, rng, int(h * w * texel * texel / 0.02) + 2, (0.01 / texel, 0.08 / texel),
                    [(90, 88, 80), (190, 188, 180), (120, 110, 95)], alpha=0.5)
    _speckle(img, rng, 0.08, 60.0, (0.5, 2.0))
    return img


def poster(h, w, texel, rng):
    """Poster: coloured ground, bold shapes, a title and columns of body text, white margin."""
    img = np.empty((h, w, 3), _F32)
    img[:] = _col(_rand_colour(rng, 120, 250))
    _scatter_shapes(img, rng, int(rng.integers(6, 16)), (0.04 / texel, 0.2 / texel))
    _scatter_shapes(img, rng, int(rng.integers(20, 60)), (0.005 / texel, 0.03 / texel))
    ink = (15, 15, 20) if rng.random() < 0.6 else (245, 245, 240)
    _text_block(img, rng, int(0.05 * w), int(0.03 * h), int(0.95 * w), int(0.18 * h), 0.05 / texel, ink)
    cols = int(rng.integers(1, 3))
    for c in range(cols):
        x0 = int((0.05 + 0.9 * c / cols) * w)
        x1 = int((0.05 + 0.9 * (c + 1) / cols) * w) - 4
        _text_block(img, rng, x0, int(0.6 * h), x1, int(0.95 * h), rng.uniform(0.01, 0.02) / texel, ink)
    m = max(2, int(0.015 / texel))
    img[:m], img[-m:], img[:, :m], img[:, -m:] = 245, 245, 245, 245
    return img


def picture(h, w, texel, rng):
    """Framed picture: a 'landscape' (sky gradient, ridges, blobs) inside a dark wooden frame."""
    yy = np.linspace(0, 1, h, dtype=_F32)[:, None, None]
    sky = np.array(_rand_colour(rng, 120, 240), _F32)
    ground = np.array(_rand_colour(rng, 20, 140), _F32)
    img = np.broadcast_to(sky * (1 - 0.5 * yy) + 0.5 * yy * ground, (h, w, 3)).copy()
    x = np.arange(w, dtype=_F32)
    for k in range(int(rng.integers(2, 5))):
        ridge = h * (0.3 + 0.15 * k + 0.1 * value_noise(1, w, 1, 0.15 / texel, rng)[0])
        c = np.array(_rand_colour(rng, 10, 180), _F32)
        mask = np.arange(h, dtype=_F32)[:, None] > ridge[None, :]
        img[mask] = 0.3 * img[mask] + 0.7 * c
    _scatter_shapes(img, rng, int(rng.integers(10, 40)), (0.005 / texel, 0.05 / texel))
    img = _shade(img, fbm(h, w, texel, rng, scales_m=(0.1, 0.03, 0.01)), 0.12)
    f = max(3, int(0.04 / texel))
    fc = _col((60, 40, 25)) * (1 + 0.2 * value_noise(h, w, 2, 20, rng))[..., None]
    img[:f], img[-f:], img[:, :f], img[:, -f:] = fc[:f], fc[-f:], fc[:, :f], fc[:, -f:]
    del x
    return img


def door(h, w, texel, rng):
    """Wooden door with raised panels, a handle, a sign and a kick plate."""
    base = (float(rng.uniform(120, 180)), float(rng.uniform(80, 120)), float(rng.uniform(45, 75)))
    img = _planks(w, h, texel, rng, base, plank_m=(0.3, 0.5), length_m=(3, 4), grain=0.3, tint=0.1)
    img = np.ascontiguousarray(img.transpose(1, 0, 2))  # vertical grain
    m = int(0.12 / texel)
    n = int(rng.integers(2, 4))
    ph = (h - (n + 1) * m) / n
    for k in range(n):
        y0 = int(m + k * (ph + m))
        cv2.rectangle(img, (m, y0), (w - m, int(y0 + ph)), tuple(c * 0.5 for c in base), 4)
        cv2.rectangle(img, (m + 6, y0 + 6), (w - m - 6, int(y0 + ph) - 6), tuple(min(c * 1.3, 255) for c in base), 2)
    hy, hx = int(0.45 * h), int(w - 0.12 / texel)
    cv2.rectangle(img, (hx - 10, hy - int(0.1 / texel)), (hx + 10, hy + int(0.1 / texel)), (200, 200, 195), -1)
    cv2.rectangle(img, (hx - int(0.12 / texel), hy - 6), (hx + 10, hy + 6), (230, 230, 225), -1)
    sy, sx = int(0.3 * h), int(0.3 * w)
    cv2.rectangle(img, (sx, sy), (sx + int(0.2 / texel), sy + int(0.08 / texel)), (240, 240, 240), -1)
    _text_block(img, rng, sx + 3, sy, sx + int(0.2 / texel) - 3, sy + int(0.08 / texel), 0.02 / texel, (20, 20, 120))
    kick = int(0.2 / texel)
    img[h - kick:] = _col((170, 170, 165)) * (1 + 0.15 * value_noise(kick, w, 1, 30, rng))[..., None]
    return img


def whiteboard(h, w, texel, rng):
    """Whiteboard: white with marker diagrams, words and smudges, in an aluminium frame."""
    img = np.empty((h, w, 3), _F32)
    img[:] = 235
    img = _shade(img, fbm(h, w, texel, rng, scales_m=(0.3, 0.1)), 0.04)
    inks = [(20, 20, 25), (30, 40, 170), (170, 30, 30), (20, 120, 40)]
    for _ in range(int(rng.integers(8, 20))):
        ink = inks[int(rng.integers(len(inks)))]
        k = rng.random()
        if k < 0.4:
            x0, y0 = int(rng.uniform(0, 0.8) * w), int(rng.uniform(0, 0.9) * h)
            _text_block(img, rng, x0, y0, min(w, x0 + int(rng.uniform(0.2, 0.6) / texel)),
                        min(h, y0 + int(rng.uniform(0.03, 0.2) / texel)), rng.uniform(0.02, 0.05) / texel, ink)
        elif k < 0.7:
            pts = np.cumsum(rng.normal(0, 0.05 / texel, (int(rng.integers(4, 12)), 2)), 0)
            pts = pts + [rng.uniform(0, w), rng.uniform(0, h)]
            cv2.polylines(img, [pts.astype(np.int32)], rng.random() < 0.3, ink, 3, cv2.LINE_AA)
        else:
            x0, y0 = int(rng.uniform(0, 0.8) * w), int(rng.uniform(0, 0.8) * h)
            x1 = x0 + int(rng.uniform(0.05, 0.3) / texel)
            y1 = y0 + int(rng.uniform(0.05, 0.2) / texel)
            cv2.rectangle(img, (x0, y0), (x1, y1), ink, 3)
    f = max(3, int(0.02 / texel))
    img[:f], img[-f:], img[:, :f], img[:, -f:] = 150, 150, 150, 150
    return img


def corkboard(h, w, texel, rng):
    """Cork board with pinned notes (each with text) and coloured pins."""
    img = np.empty((h, w, 3), _F32)
    img[:] = _col((165, 120, 75))
    img = _shade(img, value_noise(h, w, 1.0, 1.0, rng), 0.2)
    img = _shade(img, fbm(h, w, texel, rng, scales_m=(0.05, 0.01)), 0.1)
    for _ in range(int(rng.integers(4, 10))):
        nw, nh = int(rng.uniform(0.08, 0.25) / texel), int(rng.uniform(0.08, 0.3) / texel)
        x0, y0 = int(rng.uniform(0, 1) * (w - nw)), int(rng.uniform(0, 1) * (h - nh))
        cv2.rectangle(img, (x0, y0), (x0 + nw, y0 + nh), _rand_colour(rng, 170, 250), -1)
        _text_block(img, rng, x0 + 3, y0 + 3, x0 + nw - 3, y0 + nh - 3, rng.uniform(0.012, 0.02) / texel, (20, 20, 40))
        cv2.circle(img, (x0 + nw // 2, y0 + 6), max(3, int(0.006 / texel)), _rand_colour(rng, 0, 255), -1, cv2.LINE_AA)
    f = max(3, int(0.025 / texel))
    img[:f], img[-f:], img[:, :f], img[:, -f:] = 90, 90, 90, 90
    return img


def frame(h, w, texel, rng):
    """Edges of a decoration (frame sides): dark, with grain."""
    img = np.empty((h, w, 3), _F32)
    img[:] = _col((70, 55, 45))
    return _shade(img, fbm(h, w, texel, rng, scales_m=(0.05, 0.01)), 0.3)


TEXTURES: dict[str, Callable[[int, int, float, np.random.Generator], np.ndarray]] = {
    "floor": floor, "ceiling": ceiling, "brick": brick, "wallpaper": wallpaper, "blockwork": blockwork,
    "wood": wood, "fabric": fabric, "metal": metal, "paper": paper, "plastic": plastic, "concrete": concrete,
    "poster": poster, "picture": picture, "door": door, "whiteboard": whiteboard, "corkboard": corkboard,
    "frame": frame,
}


def make_texture(kind: str, size_uv_m: tuple[float, float], rng: np.random.Generator,
                 texel_m: float | None = None) -> tuple[np.ndarray, float]:
    """Albedo image (h, w, 3) uint8 of a surface of ``size_uv_m = (su, sv)`` metres, and its texel (m)."""
    if kind not in TEXTURES:
        raise ValueError(f"unknown surface kind {kind!r}; known: {', '.join(sorted(TEXTURES))}")
    texel = float(texel_m if texel_m is not None else TEXEL_M[kind])
    su, sv = size_uv_m
    w = max(2, int(np.ceil(su / texel)))
    h = max(2, int(np.ceil(sv / texel)))
    img = TEXTURES[kind](h, w, texel, rng)
    if kind in _CONTRAST_KINDS:
        img = _stretch_contrast(img, MIN_GREY_STD)
    return np.clip(img, 0, 255).astype(np.uint8), texel


#: Textures of large surfaces are stretched (about their mean) to at least this grey std.
MIN_GREY_STD = 65.0
_CONTRAST_KINDS = frozenset(TEXTURES) - {"frame"}


def _stretch_contrast(img: np.ndarray, target_std: float) -> np.ndarray:
    """Scale deviations from the mean grey so the grey std is at least ``target_std`` (before clipping)."""
    g = grey(img)
    sd = float(g.std())
    if sd >= target_std or sd < 1e-3:
        return img
    m = float(g.mean())
    return m + (img - m) * _F32(target_std / sd)
