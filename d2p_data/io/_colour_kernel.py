"""The compiled per-pixel loop of io/colour.hdr_to_sdr (numba, loaded only for HDR video)."""

from __future__ import annotations

import numpy as np
from numba import njit

_LUMA = (0.2627, 0.6780, 0.0593)  # BT.2020


@njit(cache=True, nogil=True)
def convert(signal, table, hlg, ootf, matrix, knee, peak_rel, a, b, encode, steps,
            out) -> None:  # pragma: no cover - compiled
    """signal (H, W, 3) uint16 -> out (H, W, 3) uint8. table: code -> light (HLG: scene light,
    the OOTF applied here as `ootf[int(Ys * steps)]`, its factor tabled over the luminance;
    PQ: light relative to SDR white). Light relative to SDR white, in BT.709 primaries, clipped
    at 0, max(RGB) above `knee` rolled off by the Mobius curve to 1 at `peak_rel`, then
    `encode[int(light * steps)]`."""
    height, width = signal.shape[0], signal.shape[1]
    scale = (b * b + 2 * b * knee + knee * knee) / (b - a) if peak_rel > 1.0 else 0.0
    for y in range(height):
        for x in range(width):
            r = np.float64(table[signal[y, x, 0]])
            g = np.float64(table[signal[y, x, 1]])
            bl = np.float64(table[signal[y, x, 2]])
            if hlg:  # BT.2100's OOTF: Fd = Lw Ys^(gamma - 1) E
                ys = _LUMA[0] * r + _LUMA[1] * g + _LUMA[2] * bl
                factor = ootf[min(int(max(ys, 0.0) * steps), steps)]
                r, g, bl = r * factor, g * factor, bl * factor
            c0 = max(matrix[0, 0] * r + matrix[0, 1] * g + matrix[0, 2] * bl, 0.0)
            c1 = max(matrix[1, 0] * r + matrix[1, 1] * g + matrix[1, 2] * bl, 0.0)
            c2 = max(matrix[2, 0] * r + matrix[2, 1] * g + matrix[2, 2] * bl, 0.0)
            top = max(c0, c1, c2)
            if top > knee:
                rolled = min(scale * (top + a) / (top + b), 1.0) if peak_rel > 1.0 else min(top, 1.0)
                k = rolled / top
                c0, c1, c2 = c0 * k, c1 * k, c2 * k
            out[y, x, 0] = encode[min(int(c0 * steps), steps)]
            out[y, x, 1] = encode[min(int(c1 * steps), steps)]
            out[y, x, 2] = encode[min(int(c2 * steps), steps)]
