"""The corner fit's per-pixel work (tag_fit.py's image model, its residuals and normal
equations), compiled by numba: a tag's few hundred pixels are visited once per evaluation,
with no per-pixel arrays in between (in numpy the same evaluation cost about 5x more, most of it
the overhead of its many small array operations).

Parameters, in the normal equations' order: the eight corner coordinates (pupil's order, x then
y), b (2: the image motion over the exposure), σ (the image's own blur, pixels), and the
photometry (5: g, a, o, o_x, o_y; see tag_fit.py)."""

from __future__ import annotations

import math

import numba
import numpy as np

N_PARAMS = 16


@numba.njit(cache=True)
def homography(corners: np.ndarray, n: float) -> np.ndarray:
    """G (3, 3, G[2, 2] = 1): pixels to module coordinates, for a tag n modules across whose
    black square's corners (pupil's order: module coordinates (1, n-1), (n-1, n-1), (n-1, 1),
    (1, 1)) lie at the pixels ``corners`` (4, 2). Heckbert's closed form for the unit square to
    the quad, then inverted; NaNs for a degenerate quad."""
    x0, y0 = corners[3, 0], corners[3, 1]  # the unit square's (0, 0): the top-left corner
    x1, y1 = corners[2, 0], corners[2, 1]  # (1, 0)
    x2, y2 = corners[1, 0], corners[1, 1]  # (1, 1)
    x3, y3 = corners[0, 0], corners[0, 1]  # (0, 1)
    dx1, dx2, dx3 = x1 - x2, x3 - x2, x0 - x1 + x2 - x3
    dy1, dy2, dy3 = y1 - y2, y3 - y2, y0 - y1 + y2 - y3
    det = dx1 * dy2 - dx2 * dy1
    if det == 0.0:
        return np.full((3, 3), np.nan)  # a degenerate quad
    g = (dx3 * dy2 - dx2 * dy3) / det
    h = (dx1 * dy3 - dx3 * dy1) / det
    a, b, c = x1 - x0 + g * x1, x3 - x0 + h * x3, x0
    d, e, f = y1 - y0 + g * y1, y3 - y0 + h * y3, y0
    # modules to the unit square: u = (q - 1) / (n - 2)
    m = 1.0 / (n - 2.0)
    H = np.empty((3, 3))
    H[0, 0], H[0, 1], H[0, 2] = a * m, b * m, c - (a + b) * m
    H[1, 0], H[1, 1], H[1, 2] = d * m, e * m, f - (d + e) * m
    H[2, 0], H[2, 1], H[2, 2] = g * m, h * m, 1.0 - (g + h) * m
    # G = H^-1 by the adjugate, scaled so that G[2, 2] = 1
    G = np.empty((3, 3))
    G[0, 0] = H[1, 1] * H[2, 2] - H[1, 2] * H[2, 1]
    G[0, 1] = H[0, 2] * H[2, 1] - H[0, 1] * H[2, 2]
    G[0, 2] = H[0, 1] * H[1, 2] - H[0, 2] * H[1, 1]
    G[1, 0] = H[1, 2] * H[2, 0] - H[1, 0] * H[2, 2]
    G[1, 1] = H[0, 0] * H[2, 2] - H[0, 2] * H[2, 0]
    G[1, 2] = H[0, 2] * H[1, 0] - H[0, 0] * H[1, 2]
    G[2, 0] = H[1, 0] * H[2, 1] - H[1, 1] * H[2, 0]
    G[2, 1] = H[0, 1] * H[2, 0] - H[0, 0] * H[2, 1]
    G[2, 2] = H[0, 0] * H[1, 1] - H[0, 1] * H[1, 0]
    if G[2, 2] == 0.0:
        return np.full((3, 3), np.nan)
    return G / G[2, 2]


@numba.njit(cache=True)
def damped_step(JtJ: np.ndarray, g: np.ndarray, lam: float) -> np.ndarray:
    """Levenberg-Marquardt's step: (JᵀJ + λ diag(JᵀJ)) δ = -Jᵀr."""
    A = JtJ.copy()
    for i in range(A.shape[0]):
        A[i, i] += lam * (JtJ[i, i] + 1e-9)
    return np.linalg.solve(A, -g)


@numba.njit(cache=True)
def samples(instants: int, nodes: np.ndarray, node_weights: np.ndarray, spread: float, sigma: float) -> np.ndarray:
    """(K, 4) for :func:`evaluate`: every pair of ``instants`` evenly spaced fractions of b and
    quadrature nodes (``nodes`` scaled by ``spread`` pixels, for the blur σ)."""
    m = nodes.shape[0]
    out = np.empty((instants * m, 4))
    for j in range(instants):
        for i in range(m):
            row = j * m + i
            out[row, 0] = (j + 0.5) / instants - 0.5
            out[row, 1] = nodes[i] * spread
            out[row, 2] = nodes[i] * spread / max(sigma, 1e-9)
            out[row, 3] = node_weights[i] / instants
    return out


@numba.njit(cache=True)
def pixels_inside(image: np.ndarray, G: np.ndarray, n: float, margin: float) -> tuple[np.ndarray, np.ndarray]:
    """The pixels (N, 2) of ``image`` whose module coordinates under G lie ``margin`` modules
    inside the tag's outline (0..n), and their grey levels (N,)."""
    h, w = image.shape
    p = np.empty((h * w, 2))
    values = np.empty(h * w)
    count = 0
    for y in range(h):
        for x in range(w):
            hw = 1.0 / (G[2, 0] * x + G[2, 1] * y + G[2, 2])
            qx = (G[0, 0] * x + G[0, 1] * y + G[0, 2]) * hw
            qy = (G[1, 0] * x + G[1, 1] * y + G[1, 2]) * hw
            if margin <= qx <= n - margin and margin <= qy <= n - margin:
                p[count, 0], p[count, 1] = x, y
                values[count] = image[y, x]
                count += 1
    return p[:count].copy(), values[:count].copy()


# fastmath without its no-NaN/no-inf promises: a degenerate quad must still read as one
@numba.njit(cache=True, fastmath={"contract", "reassoc", "arcp", "nsz"})
def evaluate(p: np.ndarray, values: np.ndarray, corners: np.ndarray, b: np.ndarray, samples: np.ndarray,
             sigma_frac: float, dlevel_dsigma: float, psf_dir: np.ndarray, templates: np.ndarray,
             supersample: float, pad: float, n: float, w: np.ndarray, outlier: float, eps: float, jacobian: bool):
    """The model at corners (4, 2) and exposure motion b (2,), each pixel's value the weighted
    mean over ``samples`` (K, 4: the fraction s of b, the offset t along ``psf_dir`` (2,),
    pixels, t / σ, and the weight) of the templates (H, W, 4: P and O at the lower blur
    level, P and O at the upper one; bilinear, with the interpolant's own gradient) blended
    ``sigma_frac`` of the way up; ``dlevel_dsigma``: levels per pixel of σ. The photometry is
    solved with the weights ``w``; Cauchy's scale is ``outlier`` grey levels, or, where that is
    negative, -outlier times these residuals' robust spread. Returns the robust cost, the
    residuals (N,), the photometry (5,), the residuals' new weights (N,), the weighted normal
    equations JᵀJ (16, 16) and Jᵀr (16,) (zeros without ``jacobian``) and Cauchy's scale."""
    N = p.shape[0]
    K = samples.shape[0]
    G = homography(corners, n)
    if not np.all(np.isfinite(G)):
        return np.inf, np.zeros(N), np.zeros(5), w.copy(), np.zeros((16, 16)), np.zeros(16), outlier
    # per pixel: P, O, ∇P (2), ∇O (2), dP/dlevel, dO/dlevel, Σ s∇P (2), Σ s∇O (2),
    # Σ (t/σ)∇P (2), Σ (t/σ)∇O (2), q_x, q_y, 1/w
    feats = np.empty((N, 19))
    AtA = np.zeros((5, 5))
    Atv = np.zeros(5)
    a_row = np.empty(5)
    f = sigma_frac
    offset = pad * supersample - 0.5
    H, W = templates.shape[0], templates.shape[1]
    acc = np.empty(16)
    for i in range(N):
        acc[:] = 0.0
        for j in range(K):
            s_j, t_j, ts_j, wt = samples[j, 0], samples[j, 1], samples[j, 2], samples[j, 3]
            px = p[i, 0] + s_j * b[0] + t_j * psf_dir[0]
            py = p[i, 1] + s_j * b[1] + t_j * psf_dir[1]
            hw = 1.0 / (G[2, 0] * px + G[2, 1] * py + G[2, 2])
            tx = min(max(((G[0, 0] * px + G[0, 1] * py + G[0, 2]) * hw) * supersample + offset, 0.0), W - 1.000001)
            ty = min(max(((G[1, 0] * px + G[1, 1] * py + G[1, 2]) * hw) * supersample + offset, 0.0), H - 1.000001)
            x0, y0 = int(tx), int(ty)
            fx, fy = tx - x0, ty - y0
            for t in range(2):  # P, then O, each at the two blur levels: value, gradient, level derivative
                v = 0.0
                gx = 0.0
                gy = 0.0
                dv = 0.0
                for level in range(2):
                    ch = t + 2 * level
                    v00, v01 = templates[y0, x0, ch], templates[y0, x0 + 1, ch]
                    v10, v11 = templates[y0 + 1, x0, ch], templates[y0 + 1, x0 + 1, ch]
                    top, bottom = v00 + fx * (v01 - v00), v10 + fx * (v11 - v10)
                    value = top + fy * (bottom - top)
                    # the bilinear interpolant's own gradient, per module
                    dx = ((v01 - v00) * (1 - fy) + (v11 - v10) * fy) * supersample
                    dy = (bottom - top) * supersample
                    share = f if level else 1 - f
                    v += share * value
                    gx += share * dx
                    gy += share * dy
                    dv += value if level else -value
                acc[t] += wt * v
                acc[6 + t] += wt * dv
                acc[2 + 2 * t] += wt * gx
                acc[3 + 2 * t] += wt * gy
                acc[8 + 2 * t] += wt * s_j * gx
                acc[9 + 2 * t] += wt * s_j * gy
                acc[12 + 2 * t] += wt * ts_j * gx
                acc[13 + 2 * t] += wt * ts_j * gy
        for c in range(16):
            feats[i, c] = acc[c]
        hw = 1.0 / (G[2, 0] * p[i, 0] + G[2, 1] * p[i, 1] + G[2, 2])
        feats[i, 16] = (G[0, 0] * p[i, 0] + G[0, 1] * p[i, 1] + G[0, 2]) * hw
        feats[i, 17] = (G[1, 0] * p[i, 0] + G[1, 1] * p[i, 1] + G[1, 2]) * hw
        feats[i, 18] = hw
        a_row[0], a_row[1], a_row[2] = feats[i, 0], feats[i, 1], 1.0
        a_row[3], a_row[4] = feats[i, 16] - n / 2, feats[i, 17] - n / 2
        ww = w[i] * w[i]
        for r in range(5):
            Atv[r] += ww * a_row[r] * values[i]
            for c in range(5):
                AtA[r, c] += ww * a_row[r] * a_row[c]
    for r in range(5):
        AtA[r, r] += 1e-9
    coef = np.linalg.solve(AtA, Atv)

    dG = np.empty((8, 3, 3))
    if jacobian:
        for j in range(8):
            moved = corners.copy()
            moved[j // 2, j % 2] += eps
            dG[j] = (homography(moved, n) - G) / eps
    residuals = np.empty(N)
    for i in range(N):
        residuals[i] = (feats[i, 0] * coef[0] + feats[i, 1] * coef[1] + coef[2]
                        + (feats[i, 16] - n / 2) * coef[3] + (feats[i, 17] - n / 2) * coef[4]) - values[i]
    if outlier <= 0:  # Cauchy's scale from these residuals' robust spread
        outlier = -outlier * (1.4826 * np.median(np.abs(residuals)) + 1e-6)
    w_new = np.empty(N)
    JtJ = np.zeros((16, 16))
    Jtr = np.zeros(16)
    row = np.empty(16)
    cost = 0.0
    g0, g1 = coef[0], coef[1]
    for i in range(N):
        qx, qy, hw = feats[i, 16], feats[i, 17], feats[i, 18]
        a_row[0], a_row[1], a_row[2], a_row[3], a_row[4] = feats[i, 0], feats[i, 1], 1.0, qx - n / 2, qy - n / 2
        r = residuals[i]
        u = (r / outlier) ** 2
        wi = 1.0 / math.sqrt(1.0 + u)
        w_new[i] = wi
        cost += math.log1p(u)
        if not jacobian:
            continue
        gx = g0 * feats[i, 2] + g1 * feats[i, 4]  # ∇ of the modelled image, in module coordinates
        gy = g0 * feats[i, 3] + g1 * feats[i, 5]
        px, py = p[i, 0], p[i, 1]
        for j in range(8):  # corners: through G, q = (G p)_xy / (G p)_w
            dhx = dG[j, 0, 0] * px + dG[j, 0, 1] * py + dG[j, 0, 2]
            dhy = dG[j, 1, 0] * px + dG[j, 1, 1] * py + dG[j, 1, 2]
            dhw = dG[j, 2, 0] * px + dG[j, 2, 1] * py + dG[j, 2, 2]
            row[j] = gx * (dhx - qx * dhw) * hw + gy * (dhy - qy * dhw) * hw
        # d q / d p = (G_xy - q G_w) / w: moving a sample moves where it reads the template
        d00, d01 = (G[0, 0] - qx * G[2, 0]) * hw, (G[0, 1] - qx * G[2, 1]) * hw
        d10, d11 = (G[1, 0] - qy * G[2, 0]) * hw, (G[1, 1] - qy * G[2, 1]) * hw
        sx = g0 * feats[i, 8] + g1 * feats[i, 10]  # b: the gradients weighted by s
        sy = g0 * feats[i, 9] + g1 * feats[i, 11]
        row[8] = sx * d00 + sy * d10
        row[9] = sx * d01 + sy * d11
        tx = g0 * feats[i, 12] + g1 * feats[i, 14]  # σ: the samples spread along psf_dir with it ...
        ty = g0 * feats[i, 13] + g1 * feats[i, 15]
        row[10] = (tx * (d00 * psf_dir[0] + d01 * psf_dir[1]) + ty * (d10 * psf_dir[0] + d11 * psf_dir[1])
                   + (g0 * feats[i, 6] + g1 * feats[i, 7]) * dlevel_dsigma)  # ... and the template blurs
        for c in range(5):
            row[11 + c] = a_row[c]
        for a in range(16):
            ra = row[a] * wi
            Jtr[a] += ra * r * wi
            for c in range(a, 16):
                JtJ[a, c] += ra * row[c] * wi
    for a in range(16):
        for c in range(a):
            JtJ[a, c] = JtJ[c, a]
    return cost, residuals, coef, w_new, JtJ, Jtr, outlier
