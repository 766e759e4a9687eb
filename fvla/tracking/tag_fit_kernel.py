"""The corner fit's numeric work (tag_fit.py's image model, its residuals and normal
equations, and the Levenberg-Marquardt loop over them), compiled by numba: a tag's few hundred
pixels are visited once per evaluation, with no per-pixel arrays in between, and a fit is one
call (in numpy an evaluation cost about 5x more, and the loop's own small array operations
as much again).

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
def outline(corners: np.ndarray, n: float) -> np.ndarray:
    """The pixels (4, 2) of the outline (the white border's outer corners, module coordinates 0
    and n) of a tag n modules across whose black square's corners are ``corners`` (4, 2; see
    :func:`homography`); NaNs for a degenerate quad."""
    G = homography(corners, n)
    rim = np.full((4, 2), np.nan)
    if not np.all(np.isfinite(G)) or abs(np.linalg.det(G)) < 1e-12:
        return rim
    H = np.linalg.inv(G)
    for k in range(4):
        qx = n if k in (1, 2) else 0.0
        qy = n if k >= 2 else 0.0
        w = H[2, 0] * qx + H[2, 1] * qy + H[2, 2]
        rim[k, 0] = (H[0, 0] * qx + H[0, 1] * qy + H[0, 2]) / w
        rim[k, 1] = (H[1, 0] * qx + H[1, 1] * qy + H[1, 2]) / w
    return rim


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


@numba.njit(cache=True, nogil=True)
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


@numba.njit(inline="always", fastmath={"contract", "reassoc", "arcp", "nsz"})
def _texel(templates: np.ndarray, level: int, y0: int, x0: int, fx: float, fy: float, f: float, ch: int,
           supersample: float) -> tuple[float, float, float, float]:
    """Channel ``ch`` of the templates at (x0 + fx, y0 + fy), blended ``f`` of the way from
    ``level`` to ``level + 1``: bilinear value, the interpolant's own gradient (per module) and
    the derivative by the level."""
    a00, a01 = templates[level, y0, x0, ch], templates[level, y0, x0 + 1, ch]
    a10, a11 = templates[level, y0 + 1, x0, ch], templates[level, y0 + 1, x0 + 1, ch]
    b00, b01 = templates[level + 1, y0, x0, ch], templates[level + 1, y0, x0 + 1, ch]
    b10, b11 = templates[level + 1, y0 + 1, x0, ch], templates[level + 1, y0 + 1, x0 + 1, ch]
    d00, d01, d10, d11 = b00 - a00, b01 - a01, b10 - a10, b11 - a11
    v00, v01, v10, v11 = a00 + f * d00, a01 + f * d01, a10 + f * d10, a11 + f * d11
    top, bottom = v00 + fx * (v01 - v00), v10 + fx * (v11 - v10)
    dtop, dbottom = d00 + fx * (d01 - d00), d10 + fx * (d11 - d10)
    gx = ((v01 - v00) * (1 - fy) + (v11 - v10) * fy) * supersample
    return top + fy * (bottom - top), gx, (bottom - top) * supersample, dtop + fy * (dbottom - dtop)


# fastmath without its no-NaN/no-inf promises: a degenerate quad must still read as one
@numba.njit(cache=True, fastmath={"contract", "reassoc", "arcp", "nsz"})
def evaluate(p: np.ndarray, values: np.ndarray, corners: np.ndarray, b: np.ndarray, samples: np.ndarray,
             level: int, sigma_frac: float, dlevel_dsigma: float, psf_dir: np.ndarray, templates: np.ndarray,
             supersample: float, pad: float, n: float, w: np.ndarray, outlier: float, eps: float, jacobian: bool):
    """The model at corners (4, 2) and exposure motion b (2,), each pixel's value the weighted
    mean over ``samples`` (K, 4: the fraction s of b, the offset t along ``psf_dir`` (2,),
    pixels, t / σ, and the weight) of the templates (L, H, W, 2: P and O at each blur level;
    bilinear, with the interpolant's own gradient) at ``level`` and ``level + 1``, blended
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
    H, W = templates.shape[1], templates.shape[2]
    for i in range(N):
        feats[i, :16] = 0.0
        for j in range(K):
            s_j, t_j, ts_j, wt = samples[j, 0], samples[j, 1], samples[j, 2], samples[j, 3]
            px = p[i, 0] + s_j * b[0] + t_j * psf_dir[0]
            py = p[i, 1] + s_j * b[1] + t_j * psf_dir[1]
            hw = 1.0 / (G[2, 0] * px + G[2, 1] * py + G[2, 2])
            tx = min(max(((G[0, 0] * px + G[0, 1] * py + G[0, 2]) * hw) * supersample + offset, 0.0), W - 1.000001)
            ty = min(max(((G[1, 0] * px + G[1, 1] * py + G[1, 2]) * hw) * supersample + offset, 0.0), H - 1.000001)
            x0, y0 = int(tx), int(ty)
            fx, fy = tx - x0, ty - y0
            for t in range(2):  # P, then O: value, gradient, level derivative
                v, gx, gy, dv = _texel(templates, level, y0, x0, fx, fy, f, t, supersample)
                feats[i, t] += wt * v
                feats[i, 6 + t] += wt * dv
                feats[i, 2 + 2 * t] += wt * gx
                feats[i, 3 + 2 * t] += wt * gy
                feats[i, 8 + 2 * t] += wt * s_j * gx
                feats[i, 9 + 2 * t] += wt * s_j * gy
                feats[i, 12 + 2 * t] += wt * ts_j * gx
                feats[i, 13 + 2 * t] += wt * ts_j * gy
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
    Jw = np.empty((N if jacobian else 0, 16))  # the Jacobian's rows, weighted: BLAS forms JᵀJ
    rw = np.empty(N)
    cost = 0.0
    g0, g1 = coef[0], coef[1]
    for i in range(N):
        qx, qy, hw = feats[i, 16], feats[i, 17], feats[i, 18]
        r = residuals[i]
        u = (r / outlier) ** 2
        wi = 1.0 / math.sqrt(1.0 + u)
        w_new[i] = wi
        rw[i] = r * wi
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
            Jw[i, j] = (gx * (dhx - qx * dhw) + gy * (dhy - qy * dhw)) * hw * wi
        # d q / d p = (G_xy - q G_w) / w: moving a sample moves where it reads the template
        d00, d01 = (G[0, 0] - qx * G[2, 0]) * hw, (G[0, 1] - qx * G[2, 1]) * hw
        d10, d11 = (G[1, 0] - qy * G[2, 0]) * hw, (G[1, 1] - qy * G[2, 1]) * hw
        sx = g0 * feats[i, 8] + g1 * feats[i, 10]  # b: the gradients weighted by s
        sy = g0 * feats[i, 9] + g1 * feats[i, 11]
        Jw[i, 8] = (sx * d00 + sy * d10) * wi
        Jw[i, 9] = (sx * d01 + sy * d11) * wi
        tx = g0 * feats[i, 12] + g1 * feats[i, 14]  # σ: the samples spread along psf_dir with it ...
        ty = g0 * feats[i, 13] + g1 * feats[i, 15]
        Jw[i, 10] = (tx * (d00 * psf_dir[0] + d01 * psf_dir[1]) + ty * (d10 * psf_dir[0] + d11 * psf_dir[1])
                     + (g0 * feats[i, 6] + g1 * feats[i, 7]) * dlevel_dsigma) * wi  # ... and the template blurs
        Jw[i, 11], Jw[i, 12], Jw[i, 13] = feats[i, 0] * wi, feats[i, 1] * wi, wi
        Jw[i, 14], Jw[i, 15] = (qx - n / 2) * wi, (qy - n / 2) * wi
    if jacobian:
        JtJ = np.dot(Jw.T, Jw)
        Jtr = np.dot(Jw.T, rw)
    else:
        JtJ = np.zeros((16, 16))
        Jtr = np.zeros(16)
    return cost, residuals, coef, w_new, JtJ, Jtr, outlier


@numba.njit(cache=True)
def foreshortening(G: np.ndarray, n: float) -> tuple[float, float, np.ndarray]:
    """At the tag's centre, the singular values s_max, s_min of d pixel / d module and the
    foreshortened direction (2,, the image's unit vector along s_min). The image's own blur σ
    is isotropic in the image: the templates carry σ / s_max modules of it, and the rest, across
    a tilted tag's foreshortening, is sampled along that direction (blurring the templates
    isotropically instead scaled a 60°-tilted tag by 0.3%)."""
    H = np.linalg.inv(G)
    cx = H[0, 0] * n / 2 + H[0, 1] * n / 2 + H[0, 2]
    cy = H[1, 0] * n / 2 + H[1, 1] * n / 2 + H[1, 2]
    cw = H[2, 0] * n / 2 + H[2, 1] * n / 2 + H[2, 2]
    J = np.empty((2, 2))
    for r, c_r in enumerate((cx / cw, cy / cw)):
        for c in range(2):
            J[r, c] = (H[r, c] - c_r * H[2, c]) / cw
    U, S, _ = np.linalg.svd(J)
    return S[0], S[1], np.ascontiguousarray(U[:, 1])


@numba.njit(cache=True)
def blur_samples(b: np.ndarray, sigma: float, foreshortened: float, blur_step: float, max_instants: int,
                 nodes3: np.ndarray, weights3: np.ndarray, nodes5: np.ndarray, weights5: np.ndarray) -> np.ndarray:
    """:func:`samples` for exposure motion b and image blur σ: instants ``blur_step`` pixels
    apart along b (at most ``max_instants``), and across the foreshortening (``foreshortened``:
    s_min / s_max) the σ that the template's blur leaves, by Gauss-Hermite: none up to a tenth
    of a pixel, three nodes up to half a pixel, five past it."""
    k = min(max(math.ceil(math.hypot(b[0], b[1]) / blur_step), 1), max_instants)
    extra = sigma * math.sqrt(max(0.0, 1.0 - foreshortened * foreshortened))
    if extra <= 0.1:
        return samples(k, np.zeros(1), np.ones(1), 0.0, sigma)
    if extra <= 0.5:
        return samples(k, nodes3, weights3, extra, sigma)
    return samples(k, nodes5, weights5, extra, sigma)


@numba.njit(cache=True, nogil=True)
def fit(p: np.ndarray, values: np.ndarray, corners: np.ndarray, b: np.ndarray, sigma: float, templates: np.ndarray,
        n: float, supersample: float, pad: float, sigma_step: float, blur_step: float, max_instants: int,
        iterations: int, converged_px: float, max_blur_px: float, outlier_scale: float, eps: float,
        nodes3: np.ndarray, weights3: np.ndarray, nodes5: np.ndarray, weights5: np.ndarray):
    """Levenberg-Marquardt on the corners (4, 2), b (2,) and σ from pupil's corners, over the
    pixels ``p`` (N, 2) and their ``values`` (N,), the templates (L, H, W, 2) blurred by
    ``sigma_step`` modules a level. σ stays within the levels; b no longer than
    ``max_blur_px``; the fit ends where the next step would move no corner more than
    ``converged_px``. Returns (fitted: whether the white border came out brighter than the
    black square and the fit lowered the robust cost below that of pupil's corners), corners,
    b, σ, the RMS residual, and the RMS residual at pupil's corners."""
    s_max, s_min, psf_dir = foreshortening(homography(corners, n), n)
    ratio = s_min / s_max
    levels = templates.shape[0]
    sigma_max = (levels - 1) * sigma_step * s_max
    dlevel_dsigma = 1.0 / (s_max * sigma_step)
    sigma = min(max(sigma, 0.05), sigma_max)
    c, bb = corners.copy(), b.copy()

    def at(c, bb, sigma, w, outlier, jacobian):
        x = min(max(sigma * dlevel_dsigma, 0.0), levels - 1 - 1e-9)
        kept = blur_samples(bb, sigma, ratio, blur_step, max_instants, nodes3, weights3, nodes5, weights5)
        return evaluate(p, values, c, bb, kept, int(x), x - int(x), dlevel_dsigma, psf_dir, templates,
                        supersample, pad, n, w, outlier, eps, jacobian)

    cost, r, coef, w, JtJ, g, outlier = at(c, bb, sigma, np.ones(len(p)), -outlier_scale, True)
    rms_before = math.sqrt(np.mean(r * r))
    if coef[0] <= 0:  # the white border must be brighter than the black square
        return False, c, bb, sigma, rms_before, rms_before
    cost_before = cost
    lam = 1e-3
    for _ in range(iterations):
        done = True  # unless a step lowers the cost
        for attempt in range(4):
            step = damped_step(JtJ, g, lam)
            small = np.abs(step[:8]).max() < converged_px
            if small and attempt == 0:
                break  # converged: the next full step would move no corner further than converged_px
            c_new = c + step[:8].reshape(4, 2)
            b_new = bb + step[8:10]
            sigma_new = min(max(sigma + step[10], 0.0), sigma_max)
            if math.hypot(b_new[0], b_new[1]) <= max_blur_px:
                # a small step after a rejection is the last: its normal equations are not needed
                trial = at(c_new, b_new, sigma_new, w, outlier, not small)
                if trial[0] < cost:
                    c, bb, sigma = c_new, b_new, sigma_new
                    cost, r, coef, w, JtJ, g = trial[0], trial[1], trial[2], trial[3], trial[4], trial[5]
                    lam = max(lam / 10, 1e-7)
                    done = small
                    break
            lam *= 10
        if done:
            break
    rms = math.sqrt(np.mean(r * r))
    return cost < cost_before, c, bb, sigma, rms, rms_before  # (a NaN cost fails too)
