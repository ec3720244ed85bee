"""Handedness of a self-calibration: which of a solution and its mirror image is the layout.

Relative (and absolute) lengths are invariant under a reflection, so only the nominal layout
can say which side of the B1-B2-B3 plane the other stations (and the home point) are on. The
evidence is every out-of-plane coordinate of the nominal - each station 4..n and the home
point when one is given - expressed, like the solution, as signed distances z from the
B1-B2-B3 plane (the z of the 321 frame).

The nominal coordinates are taken as uncertain: each coordinate of a nominal station has
standard uncertainty ``nominal_sigma`` (the home point ``home_sigma``), independent and
isotropic. The z's of the nominal then have the covariance C = G diag(sigma^2) G^T, G the
Jacobian of the z's with respect to all nominal coordinates (B1, B2, B3 define the plane, so
their errors tilt it and enter every z). For a solution with out-of-plane coordinates z_s,
the log likelihood ratio of "the nominal is a noisy copy of the solution" against "... of its
mirror image" is 2 z_n^T C^-1 z_s, and

    evidence = z_n^T C^-1 z_s / sqrt(z_s^T C^-1 z_s)

is, under the first hypothesis, normal with unit variance and mean sqrt(z_s^T C^-1 z_s)
(the distance between the solution and its mirror image in units of the nominal's
uncertainty): the evidence is in sigma units, positive when the nominal supports the
solution's handedness, and Phi(-|evidence|) is the probability that a nominal this far on
the solution's side comes from the mirror image. It is a sum of per-source contributions
z_n,k (C^-1 z_s)_k / sqrt(z_s^T C^-1 z_s), one per out-of-plane station and the home point.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b over the last axis (cheaper than np.cross for these few vectors)."""
    return np.stack([a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1],
                     a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2],
                     a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]], axis=-1)


def out_of_plane_coordinates(points: np.ndarray) -> np.ndarray:
    """Signed distances of ``points[3:]`` from the plane of points 0, 1, 2 (the z of the
    321 frame: +z = (B2 - B1) x (B3 - B1))."""
    P = np.asarray(points, float)
    u = P[1] - P[0]
    v = P[2] - P[0]
    nrm = _cross(u, v)
    nrm /= math.sqrt(float(nrm @ nrm))
    return (P[3:] - P[0]) @ nrm


def out_of_plane_jacobian(points: np.ndarray) -> np.ndarray:
    """Jacobian (N - 3, N, 3) of :func:`out_of_plane_coordinates` with respect to every
    coordinate of ``points`` (N, 3) (analytic; exact to first order)."""
    P = np.asarray(points, float)
    N = P.shape[0]
    u = P[1] - P[0]
    v = P[2] - P[0]
    w = _cross(u, v)
    wn = math.sqrt(float(w @ w))
    nrm = w / wn
    r = P[3:] - P[0]  # (K, 3)
    z = r @ nrm
    g = (r - z[:, None] * nrm) / wn  # in-plane offsets over |u x v|
    dB2 = _cross(v, g)  # d z_k / d B2 = v x g_k
    dB3 = _cross(g, u)  # d z_k / d B3 = g_k x u
    K = N - 3
    G = np.zeros((K, N, 3))
    G[:, 0] = -nrm - dB2 - dB3
    G[:, 1] = dB2
    G[:, 2] = dB3
    G[np.arange(K), 3 + np.arange(K)] = nrm
    return G


def nominal_z_and_covariance(points: np.ndarray, sigmas: np.ndarray
                             ) -> tuple[np.ndarray, np.ndarray]:
    """(:func:`out_of_plane_coordinates`, and their covariance G diag(sigma^2) G^T with G
    :func:`out_of_plane_jacobian`) in one pass, without forming the (K, N, 3) Jacobian (the
    self-calibration's hot path: ~20 µs); ``sigmas`` (N,) isotropic, independent.

    With g_k the in-plane offset of point k over |u x v| and [a]_x the cross-product
    matrix: dz_k/dB2 = v x g_k, dz_k/dB3 = g_k x u, dz_k/dB1 = -n - dB2 - dB3 and
    dz_k/dP_k = n, so C = s1^2 G1 G1^T + s2^2 G2 G2^T + s3^2 G3 G3^T + diag(s_k^2)."""
    P = np.asarray(points, float)
    s2 = np.square(np.asarray(sigmas, float))
    (a0, a1, a2), (b0, b1, b2), (c0, c1, c2) = P[:3].tolist()
    u0, u1, u2 = b0 - a0, b1 - a1, b2 - a2
    v0, v1, v2 = c0 - a0, c1 - a1, c2 - a2
    w0, w1, w2 = u1 * v2 - u2 * v1, u2 * v0 - u0 * v2, u0 * v1 - u1 * v0
    wn = math.sqrt(w0 * w0 + w1 * w1 + w2 * w2)
    nrm = np.array([w0 / wn, w1 / wn, w2 / wn])
    r = P[3:] - P[0]
    z = r @ nrm
    g = (r - np.outer(z, nrm)) / wn
    # v x g_k = [v]_x g_k and g_k x u = -[u]_x g_k, row-wise as products with [.]_x^T
    d2 = g @ np.array([[0.0, v2, -v1], [-v2, 0.0, v0], [v1, -v0, 0.0]])
    d3 = g @ np.array([[0.0, -u2, u1], [u2, 0.0, -u0], [-u1, u0, 0.0]])
    d1 = -nrm - d2 - d3
    cov = s2[0] * (d1 @ d1.T) + s2[1] * (d2 @ d2.T) + s2[2] * (d3 @ d3.T)
    cov.flat[::cov.shape[0] + 1] += s2[3:]
    return z, cov


def handedness_evidence(z_nominal: np.ndarray, z_solution: np.ndarray, cov: np.ndarray
                        ) -> tuple[float, np.ndarray]:
    """(evidence in sigma units, per-source contributions (K,)) that the solution's
    out-of-plane coordinates ``z_solution`` have the nominal's handedness (module
    docstring); 0 when the solution has no out-of-plane extent."""
    if cov.shape[0] == 1:
        a = z_solution / cov[0, 0]
    elif cov.shape[0] == 2:  # station 4 and the home point: the common case, closed form
        (c00, c01), (c10, c11) = cov.tolist()
        z0, z1 = z_solution.tolist()
        det = c00 * c11 - c01 * c10
        a = np.array([(c11 * z0 - c01 * z1) / det, (c00 * z1 - c10 * z0) / det])
    else:
        a = np.linalg.solve(cov, z_solution)
    norm2 = float(z_solution @ a)
    if not norm2 > 0:
        return 0.0, np.zeros_like(z_solution)
    contrib = z_nominal * a / math.sqrt(norm2)
    return float(contrib.sum()), contrib


def mirror_probability(evidence: float) -> float:
    """Phi(-|evidence|): chance that evidence this strong comes from the mirror image."""
    return 0.5 * math.erfc(abs(evidence) / math.sqrt(2.0))


def decide(nominal_points: np.ndarray | None, labels: list[str], sigmas: np.ndarray | None,
           z_solution: np.ndarray, option_sign: int | None, ref: int,
           min_evidence: float) -> tuple[bool, dict[str, Any]]:
    """Whether to reflect the solution, and the ``handedness`` record of the result.

    nominal_points : (N, 3) nominal stations (then the home point, if given) in any frame,
        or None without a nominal; ``labels`` name the out-of-plane sources (N - 3);
        ``sigmas`` (N,) their coordinates' standard uncertainties.
    z_solution : (N - 3,) the solution's out-of-plane coordinates, same order (321 frame).
    option_sign : the explicit ``out_of_plane_sign`` option (overrides the evidence).
    ref : index (into z_solution) of the reference station whose sign is reported.
    Returns (reflect, record); ``record`` holds the figures *after* the reflection.
    """
    zs = np.asarray(z_solution, float)
    evidence = None
    contrib = None
    zn = None
    if nominal_points is not None and sigmas is not None:
        zn, cov = nominal_z_and_covariance(nominal_points, sigmas)
        evidence, contrib = handedness_evidence(zn, zs, cov)
    if option_sign is not None:
        want = 1 if option_sign > 0 else -1
        reflect = bool(zs[ref] != 0 and np.sign(zs[ref]) != want)
        source = "option"
        decided = True
    elif evidence is not None:
        reflect = evidence < 0
        source = "nominal"
        decided = abs(evidence) >= min_evidence
    else:
        reflect = bool(zs[ref] > 0)  # the paper's convention: station 4 below the plane
        source = "convention"
        decided = False
    zf = -zs if reflect else zs
    rec: dict[str, Any] = {
        "decided": bool(decided), "source": source,
        "sign": (1 if zf[ref] > 0 else -1), "reference": labels[ref],
        "reflected": bool(reflect), "threshold": float(min_evidence),
        "evidence": None, "mirror_probability": None, "contributions": [],
    }
    if evidence is not None and contrib is not None and zn is not None:
        ev = -evidence if reflect else evidence
        rec["evidence"] = float(ev)
        rec["mirror_probability"] = mirror_probability(ev) if ev > 0 else \
            1.0 - mirror_probability(ev)
        rec["contributions"] = [
            {"source": labels[k], "z_nominal": float(zn[k]), "z_solution": float(zf[k]),
             "sigma": float(sigmas[3 + k]) if sigmas is not None else None,
             "evidence": float(-contrib[k] if reflect else contrib[k])}
            for k in range(zs.size)]
    return reflect, rec
