"""Green's-function reference solution of steady O2 transport (independent of the finite-volume solver).

The method of Secomb et al. 2004 (Ann Biomed Eng 32:1519, GreensV4), written from the equations:
vessels are split into straight sub-segments s (length <= ``max_sub_um``) that are line sources of
strength q_s (O2 leaving the vessel, m^3 O2/s); the tissue is sampled at the centres x_k of an
m^3 grid of the box (volume V_k each) that are sinks V_k M(P_k), M = M0 P / (P + P0). With the
Green's function G(r) = 1 / (4 pi (D alpha) r) of the infinite medium

    P(x) = G0 + sum_s G_v(x, s) q_s - sum_k G_t(x, k) V_k M(P_k)            (tissue, wall)
    P_b,s = P_w,s + K(D_s) q_s / l_s                                          (intravascular resistance)
    C_b(P_b,s) = C_in,s - q_s / (2 |Q_s|),  C_out,s = C_in,s - q_s / |Q_s|    (convection, upwind mixing)
    sum_s q_s = sum_k V_k M(P_k)                                              (fixes G0)

G_v is the potential of a uniform line source (evaluated at no less than R from its axis, so the
self term is the wall value at the sub-segment's centre), G_t that of a uniform ball of volume V_k.
``images=True`` adds the mirror images of every source in the 26 neighbour boxes (reflections in
the faces, edges and corners), which approximates the closed (no-flux) box of the finite-volume
model; ``images=False`` is GreensV4's infinite medium. The content C_b(P) = alpha_b P + C0 H S(P)
with its exact inverse is that of :mod:`.haemoglobin`; contents are affine in q (mixing is linear),
so the whole system is solved by damped Newton on (q, G0, P_k) with a dense Jacobian.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from . import haemoglobin as hb
from .network import Network
from .transport import OxygenParams


@dataclass
class GreensSolution:
    po2_tissue: np.ndarray  # [m^3] Pa at the tissue points (flat z, y, x order)
    points: np.ndarray  # [m^3, 3] m
    po2_blood: np.ndarray  # [Ns] Pa at the sub-segment centres
    sub_length: np.ndarray  # [Ns] m
    po2_node: np.ndarray  # [n_nodes] Pa: mixed blood pO2 at every node (nan where no flow leaves)
    consumed: float  # m^3 O2/s
    delivered: float
    outflow: float
    g0: float
    newton_iterations: int


def _line_potential(x, a, b, radius):
    """sum over line sources a->b (each [S, 3]) of the potential per unit strength at points x [P, 3]:
    ln((ra + rb + l) / (ra + rb - l)) / l, with the distance from the axis clamped to >= radius."""
    t = b - a
    length = np.linalg.norm(t, axis=1)
    u = t / length[:, None]
    d = x[:, None, :] - a[None]  # [P, S, 3]
    s = (d * u[None]).sum(-1)
    perp2 = np.maximum((d * d).sum(-1) - s**2, 0.0)
    perp2 = np.maximum(perp2, radius[None] ** 2)
    ra = np.sqrt(s**2 + perp2)
    rb = np.sqrt((s - length[None]) ** 2 + perp2)
    return np.log((ra + rb + length[None]) / (ra + rb - length[None])) / length[None]


def _ball_potential(x, y, r_eq):
    """potential per unit strength (times 4 pi) at x [P, 3] of uniform balls of radius r_eq at y [K, 3]."""
    r = np.sqrt(((x[:, None, :] - y[None]) ** 2).sum(-1))
    inside = (3 * r_eq**2 - r**2) / (2 * r_eq**3)
    return np.where(r >= r_eq, 1.0 / np.maximum(r, 1e-300), inside)


def _images(lo, hi, images: bool):
    """Reflection maps (sign per axis, offset per axis) of the box copies: y -> sign y + offset."""
    if not images:
        return [(np.ones(3), np.zeros(3))]
    out = []
    for kx in (-1, 0, 1):
        for ky in (-1, 0, 1):
            for kz in (-1, 0, 1):
                k = np.array([kx, ky, kz])
                sign = np.where(k == 0, 1.0, -1.0)
                off = np.where(k == -1, 2 * lo, np.where(k == 1, 2 * hi, 0.0))
                out.append((sign, off))
    return out


def solve_greens(net: Network, flow_m3s: np.ndarray, haematocrit: np.ndarray, params: OxygenParams,
                 m: int = 16, max_sub_um: float = 5.0, images: bool = True, tol: float = 1e-10,
                 max_newton: int = 40, chunk: int = 512) -> GreensSolution:
    """Steady O2 for the flows ``flow_m3s`` [n_seg] (positive from edges[e,0] to edges[e,1]) on the box
    of ``net`` with m^3 tissue points and the constants of ``params`` (paper or secomb preset)."""
    lo, hi = net.box_lo, net.box_hi
    da = params.d_alpha_tissue
    # --- sub-segments, ordered along the flow ----------------------------------------------------
    sub_a, sub_b, sub_r, sub_seg = [], [], [], []
    for e, (i, j) in enumerate(net.edges):
        up, down = (i, j) if flow_m3s[e] >= 0 else (j, i)
        n_sub = max(1, int(np.ceil(net.lengths[e] * 1e6 / max_sub_um)))
        f = np.linspace(0, 1, n_sub + 1)
        pts = net.nodes[up][None] + f[:, None] * (net.nodes[down] - net.nodes[up])[None]
        sub_a.append(pts[:-1])
        sub_b.append(pts[1:])
        sub_r += [net.radii[e]] * n_sub
        sub_seg += [e] * n_sub
    sub_a, sub_b = np.concatenate(sub_a), np.concatenate(sub_b)
    sub_r, sub_seg = np.array(sub_r), np.array(sub_seg)
    ns = len(sub_r)
    length = np.linalg.norm(sub_b - sub_a, axis=1)
    mid = 0.5 * (sub_a + sub_b)
    qabs = np.abs(flow_m3s[sub_seg])
    cap = params.hb_capacity * np.asarray(haematocrit)[sub_seg]
    k_res = params.resistance_scale * hb.intravascular_resistance(2 * sub_r * 1e6) / length  # Pa s / m^3
    # --- contents affine in q: C_mid = a + A q, node outflow contents ------------------------------
    s_in = float(hb.saturation(torch.tensor(params.po2_inlet), params.p50, params.hill_n)[0])
    a_mid, a_mat = np.zeros(ns), np.zeros((ns, ns))
    node_a, node_mat = {}, {}
    first = {e: int(np.flatnonzero(sub_seg == e)[0]) for e in range(net.n_segments)}
    count = np.bincount(sub_seg, minlength=net.n_segments)
    up_node = np.where(flow_m3s >= 0, net.edges[:, 0], net.edges[:, 1])
    down_node = np.where(flow_m3s >= 0, net.edges[:, 1], net.edges[:, 0])
    seg_out_a, seg_out_mat = {}, {}
    pending = set(range(net.n_segments))
    while pending:
        progressed = False
        for e in sorted(pending):
            n0 = up_node[e]
            feeding = [f for f in range(net.n_segments) if down_node[f] == n0 and f != e]
            if any(f in pending for f in feeding):
                continue
            if n0 not in node_a:
                if not feeding:  # inflow boundary node
                    c_node = params.alpha_blood * params.po2_inlet + params.hb_capacity * haematocrit[e] * s_in
                    node_a[n0], node_mat[n0] = c_node, np.zeros(ns)
                else:
                    w = np.array([abs(flow_m3s[f]) for f in feeding])
                    node_a[n0] = sum(wf * seg_out_a[f] for wf, f in zip(w, feeding)) / w.sum()
                    node_mat[n0] = sum(wf * seg_out_mat[f] for wf, f in zip(w, feeding)) / w.sum()
            ca, cm = node_a[n0], node_mat[n0].copy()
            for s in range(first[e], first[e] + count[e]):
                a_mid[s], a_mat[s] = ca, cm
                a_mat[s, s] -= 0.5 / qabs[s]
                cm = cm.copy()
                cm[s] -= 1.0 / qabs[s]
            seg_out_a[e], seg_out_mat[e] = ca, cm
            pending.discard(e)
            progressed = True
        if not progressed:
            raise ValueError("greens: the flows contain a cycle; the reference needs an acyclic flow network")
    # --- Green's matrices ----------------------------------------------------------------------
    h = (hi - lo) / m
    axes = [lo[d] + (np.arange(m) + 0.5) * h[d] for d in range(3)]
    zz, yy, xx = np.meshgrid(axes[2], axes[1], axes[0], indexing="ij")
    pts = np.stack([xx.ravel(), yy.ravel(), zz.ravel()], axis=1)
    vol = float(np.prod(h))
    r_eq = (3 * vol / (4 * np.pi)) ** (1 / 3)
    nt = len(pts)
    g_vv, g_tv = np.zeros((ns, ns)), np.zeros((nt, ns))
    g_vt, g_tt = np.zeros((ns, nt)), np.zeros((nt, nt))
    for sign, off in _images(lo, hi, images):
        ia, ib = sub_a * sign + off, sub_b * sign + off
        g_vv += _line_potential(mid, ia, ib, sub_r)
        for c0 in range(0, nt, chunk):
            sl = slice(c0, c0 + chunk)
            g_tv[sl] += _line_potential(pts[sl], ia, ib, sub_r)
            g_tt[sl] += _ball_potential(pts[sl], pts * sign + off, r_eq)
        g_vt += _ball_potential(mid, pts * sign + off, r_eq)
    scale = 1 / (4 * np.pi * da)  # sources q_s in m^3 O2/s; sinks as rates per volume (x V_k)
    g_vv, g_tv, g_vt, g_tt = g_vv * scale, g_tv * scale, g_vt * scale * vol, g_tt * scale * vol
    # --- damped Newton on x = (q, G0, P) ---------------------------------------------------------
    def blood(q):
        c = a_mid + a_mat @ q
        p = hb.po2_from_content(torch.as_tensor(c), params.alpha_blood, torch.as_tensor(cap), params.p50,
                                params.hill_n).numpy()
        dcdp = hb.content(torch.as_tensor(p), params.alpha_blood, torch.as_tensor(cap), params.p50,
                          params.hill_n)[1].numpy()
        return p, dcdp

    def residual(q, g0, p):
        mm, _ = (x.numpy() for x in params.uptake(torch.as_tensor(p)))
        pb, _ = blood(q)
        f1 = pb - k_res * q - g0 - g_vv @ q + g_vt @ mm
        f2 = q.sum() - vol * mm.sum()
        f3 = p - g0 - g_tv @ q + g_tt @ mm
        return np.concatenate([f1, [f2], f3])

    q = np.zeros(ns)
    g0 = 0.5 * params.po2_inlet
    p = np.full(nt, 0.5 * params.po2_inlet)
    res = residual(q, g0, p)
    pscale = params.po2_inlet
    it = 0
    for it in range(1, max_newton + 1):
        mm, dmm = (x.numpy() for x in params.uptake(torch.as_tensor(p)))
        _, dcdp = blood(q)
        jac = np.zeros((ns + 1 + nt, ns + 1 + nt))
        jac[:ns, :ns] = a_mat / dcdp[:, None] - np.diag(k_res) - g_vv
        jac[:ns, ns] = -1
        jac[:ns, ns + 1:] = g_vt * dmm[None]
        jac[ns, :ns] = 1
        jac[ns, ns + 1:] = -vol * dmm
        jac[ns + 1:, :ns] = -g_tv
        jac[ns + 1:, ns] = -1
        jac[ns + 1:, ns + 1:] = np.eye(nt) + g_tt * dmm[None]
        dx = np.linalg.solve(jac, -res)
        lam, norm0 = 1.0, np.linalg.norm(res)
        for _ in range(20):
            qn, g0n = q + lam * dx[:ns], g0 + lam * dx[ns]
            pn = np.clip(p + lam * dx[ns + 1:], 0.0, params.po2_inlet)
            rn = residual(qn, g0n, pn)
            if np.linalg.norm(rn) < norm0 or lam < 1e-4:
                break
            lam *= 0.5
        change = max(np.abs(pn - p).max(), np.abs(g0n - g0)) / pscale
        q, g0, p, res = qn, g0n, pn, rn
        if change < tol:
            break
    pb, _ = blood(q)
    mm = params.uptake(torch.as_tensor(p))[0].numpy()
    # node pO2 of the mixed blood leaving each node, and at the outflow ends
    po2_node = np.full(net.n_nodes, np.nan)
    c_nodes = {n: node_a[n] + node_mat[n] @ q for n in node_a}
    for e in range(net.n_segments):
        c_out = seg_out_a[e] + seg_out_mat[e] @ q
        n1 = down_node[e]
        if net.degree[n1] == 1:
            c_nodes[n1] = c_out
    outflow = 0.0
    for n, cval in c_nodes.items():
        e = net.boundary_segment(n) if net.degree[n] == 1 else int(np.flatnonzero((net.edges == n).any(1))[0])
        po2_node[n] = float(hb.po2_from_content(torch.tensor(cval), params.alpha_blood,
                                                params.hb_capacity * haematocrit[e], params.p50, params.hill_n))
        if net.degree[n] == 1 and down_node[e] == n:
            outflow += abs(flow_m3s[e]) * cval
    delivered = sum(abs(flow_m3s[e]) * node_a[up_node[e]] for e in range(net.n_segments)
                    if net.degree[up_node[e]] == 1)
    return GreensSolution(p, pts, pb, length, po2_node, float(vol * mm.sum()), float(delivered), float(outflow),
                          float(g0), it)
