#!/usr/bin/env python3
"""What square_well's crater allows without a planner: non-adaptive tilings and a greedy
one-shot-lookahead planner on the nominal crater model (docs/robust-planning.md, "How
far the crater lets a well be finished").

The crater is the planner's nominal super-Gaussian (engine/src/model/lti.rs defaults);
shots are vertical and depths add (no incidence loss, no tilt), on square_well's 10 x 10 mm
grid at 0.1 mm, scored with SPEC section 5's metrics over the ROI (the well dilated by
1 mm). Only numpy is needed:

    python3 scripts/well_tiling_bound.py tilings          # grid search over tilings
    python3 scripts/well_tiling_bound.py greedy --lam 3   # greedy from an empty well
    python3 scripts/well_tiling_bound.py greedy --lam 3 --start-grid 1.2 0.6 2.0
"""
import argparse

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

A, SIGMA, P, PHI, E_MAX = 0.333885, 0.483187, 12.72661, 1.939, 11.071
N, H, R = 100, 0.1, 7  # grid cells per side, spacing (mm), kernel half-width (cells)
x = (np.arange(N) - N / 2 + 0.5) * H
X, Y = np.meshgrid(x, x)
G = np.where((np.abs(X) < 3) & (np.abs(Y) < 3), 2.0, 0.0)  # objective depth
ROI = (np.abs(X) < 4) & (np.abs(Y) < 4)


def crater(r2, e):
    """Removed depth (mm) at squared radius r2 (mm^2) for energy e (J)."""
    q = r2 / (2 * SIGMA * SIGMA)
    return A * np.maximum(e * np.exp(-(q**P)) - PHI, 0.0)


def score(d):
    d = np.maximum(d, 0.0)
    o, u, g = np.maximum(d - G, 0)[ROI], np.maximum(G - d, 0)[ROI], G[ROI]
    iou = np.minimum(d, G)[ROI].sum() / np.maximum(d, G)[ROI].sum()
    return iou, 100 * o.sum() / g.sum(), 100 * u.sum() / g.sum()


def grid_tiling(spacing, inset, layers=1, hexagonal=False, depth=2.0):
    """Shots on a square (or hexagonal) lattice inside the well, `layers` layers of
    `depth / layers` each, every layer shifted by `spacing / layers` along both axes."""
    d, shots = np.zeros_like(X), 0
    lo, hi = -3 + inset, 3 - inset
    e = PHI + (depth / layers) / A
    row = spacing * (np.sqrt(3) / 2 if hexagonal else 1)
    for layer in range(layers):
        shift = layer * spacing / layers
        for j, yc in enumerate(np.arange(lo, hi + 1e-9, row)):
            xs = np.arange(lo, hi + 1e-9, spacing) + (spacing / 2 if hexagonal and j % 2 else 0)
            for xc in xs[xs <= hi + 1e-9]:
                cx, cy = min(max(xc + shift, lo), hi), min(max(yc + shift, lo), hi)
                d += crater((X - cx) ** 2 + (Y - cy) ** 2, e)
                shots += 1
    return d, shots


def tilings():
    rows = []
    for layers in (1, 2, 3, 4):
        for spacing in np.arange(0.70, 1.31, 0.05):
            for inset in np.arange(0.30, 0.75, 0.05):
                for hexagonal in (False, True):
                    d, shots = grid_tiling(spacing, inset, layers, hexagonal)
                    rows.append((*score(d), layers, spacing, inset, hexagonal, shots))
    rows.sort(key=lambda r: -r[0])
    fmt = "IoU {:.3f}  %OC {:4.1f}  %UC {:4.1f}  layers {}  spacing {:.2f}  inset {:.2f}  hex {}  shots {}"
    print("best tilings:")
    for r in rows[:5]:
        print("  " + fmt.format(*r))
    print("best with %OC <= 4:")
    for r in [r for r in rows if r[1] <= 4][:3]:
        print("  " + fmt.format(*r))


def greedy(lam, start=None, max_shots=400):
    """Adds, one at a time, the shot (aim on the 0.1 mm grid, one of 60 energies) that
    lowers sum((u + lam o)^2) over the ROI most; stops when none lowers it."""
    k = (np.arange(2 * R + 1) - R) * H
    kx, ky = np.meshgrid(k, k)
    kernels = [crater(kx**2 + ky**2, e) for e in np.linspace(PHI + 0.05, E_MAX, 60)]
    d, shots = (grid_tiling(*start) if start else (np.zeros_like(X), 0))
    if start:
        print("start: {} shots, IoU {:.3f} %OC {:.1f} %UC {:.1f}".format(shots, *score(d)))
    roi = ROI.astype(float)

    def cost(dw, gw, rw):
        return rw * (np.maximum(gw - dw, 0) + lam * np.maximum(dw - gw, 0)) ** 2

    win = (2 * R + 1,) * 2
    gw, rw = sliding_window_view(np.pad(G, R), win), sliding_window_view(np.pad(roi, R), win)
    added = 0
    while added < max_shots:
        dw = sliding_window_view(np.pad(d, R), win)
        base = cost(dw, gw, rw).sum(axis=(2, 3))
        best = (0.0, None)
        for i, kern in enumerate(kernels):
            change = cost(dw + kern, gw, rw).sum(axis=(2, 3)) - base
            j = np.unravel_index(np.argmin(change), change.shape)
            if change[j] < best[0] - 1e-9:
                best = (change[j], (i, j))
        if best[1] is None:
            break
        i, (iy, ix) = best[1]
        padded = np.pad(d, R)
        padded[iy : iy + 2 * R + 1, ix : ix + 2 * R + 1] += kernels[i]
        d = padded[R:-R, R:-R]
        added += 1
    print("greedy (lambda {}): stopped after {} added shots: IoU {:.3f} %OC {:.1f} %UC {:.1f}".format(lam, added, *score(d)))


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    sub.add_parser("tilings")
    g = sub.add_parser("greedy")
    g.add_argument("--lam", type=float, default=3.0)
    g.add_argument("--start-grid", nargs=3, type=float, metavar=("SPACING", "INSET", "DEPTH"))
    a = ap.parse_args()
    if a.cmd == "tilings":
        tilings()
    else:
        start = (a.start_grid[0], a.start_grid[1], 1, False, a.start_grid[2]) if a.start_grid else None
        greedy(a.lam, start)
