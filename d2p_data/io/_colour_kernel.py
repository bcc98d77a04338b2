"""The compiled per-pixel loop of io/colour.hdr_to_sdr. numba is loaded and the loop compiled
on the first HDR frame (importing numba takes a quarter of a second; SDR video never needs it)."""

from __future__ import annotations

import numpy as np

_compiled = None


def convert(signal, table, hlg, luma, ootf, matrix, knee, peak_rel, rolloff, encode, steps, out) -> None:
    """_loop, compiled once a process (numba's cache keeps the machine code between processes)."""
    global _compiled
    if _compiled is None:
        from numba import njit

        _compiled = njit(cache=True, nogil=True)(_loop)
    _compiled(signal, table, hlg, luma, ootf, matrix, knee, peak_rel, rolloff, encode, steps, out)


def _loop(
    signal, table, hlg, luma, ootf, matrix, knee, peak_rel, rolloff, encode, steps, out
) -> None:  # pragma: no cover - compiled
    """signal (H, W, 3) uint16 -> out (H, W, 3) uint8. table: code -> light (HLG: scene light,
    the OOTF applied here as `ootf[int(Ys * steps)]`, its factor tabled over the luminance;
    PQ: light relative to SDR white). Light relative to SDR white, in BT.709 primaries, clipped
    at 0, max(RGB) above `knee` scaled by `rolloff` (colour.mobius, tabled from the knee to
    `peak_rel`), then `encode[int(light * steps)]`."""
    height, width = signal.shape[0], signal.shape[1]
    for y in range(height):
        for x in range(width):
            r = np.float64(table[signal[y, x, 0]])
            g = np.float64(table[signal[y, x, 1]])
            bl = np.float64(table[signal[y, x, 2]])
            if hlg:  # BT.2100's OOTF: Fd = Lw Ys^(gamma - 1) E
                ys = luma[0] * r + luma[1] * g + luma[2] * bl
                factor = ootf[min(int(max(ys, 0.0) * steps), steps)]
                r, g, bl = r * factor, g * factor, bl * factor
            c0 = max(matrix[0, 0] * r + matrix[0, 1] * g + matrix[0, 2] * bl, 0.0)
            c1 = max(matrix[1, 0] * r + matrix[1, 1] * g + matrix[1, 2] * bl, 0.0)
            c2 = max(matrix[2, 0] * r + matrix[2, 1] * g + matrix[2, 2] * bl, 0.0)
            top = max(c0, c1, c2)
            if top > knee:
                if top >= peak_rel:  # past the peak the curve is 1 (min(top, 1) when the peak is below white)
                    k = min(1.0, 1.0 / top)
                else:
                    k = rolloff[min(int((top - knee) / (peak_rel - knee) * steps), steps)]
                c0, c1, c2 = c0 * k, c1 * k, c2 * k
            out[y, x, 0] = encode[min(int(c0 * steps), steps)]
            out[y, x, 1] = encode[min(int(c1 * steps), steps)]
            out[y, x, 2] = encode[min(int(c2 * steps), steps)]
