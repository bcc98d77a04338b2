"""The colour of decoded video: what a stream declares, how YUV becomes RGB, and HDR to SDR.

Phones record HDR by default (iPhones: 10-bit HEVC, BT.2020 primaries, HLG transfer; Android
with HDR on: HLG or HDR10/PQ). Decoded as if it were SDR, such video comes out dark and washed
out. The published frames are SDR BT.709, as a phone's gallery shows them, made from HDR by a
standard, documented mapping (docs/frames.md, "Colour"):

1. YUV -> non-linear R'G'B' with the matrix and range the stream declares (BT.2020 NCL for
   HDR); an untagged stream gets BT.709 when it is HD, BT.601 (SMPTE 170M) when SD.
2. R'G'B' -> display light (cd/m2) by ITU-R BT.2100: the PQ EOTF, or for HLG the inverse OETF
   and the OOTF of a 1000 cd/m2 display (system gamma 1.2).
3. ITU-R BT.2408's mapping of HDR reference white (203 cd/m2) to SDR reference white: light is
   divided by 203, so SDR white is 1.0.
4. BT.2020 -> BT.709 primaries (ITU-R BT.2087's linear matrix), negatives clipped.
5. Highlights above the knee (0.9 of SDR white) are rolled off to 1.0 with the Mobius curve
   (mpv's and FFmpeg's `tonemap=mobius`), applied to max(R, G, B) so hue is kept; the signal's
   peak is the display peak of step 2 (HLG) or the stream's mastering peak (PQ, 1000 cd/m2
   when the stream does not say).
6. Display light -> SDR signal with the inverse of BT.1886's EOTF (gamma 2.4), 8 bits.

SDR sources are decoded exactly as before (steps 1 and the 8-bit conversion only).
"""

from __future__ import annotations

import functools
from dataclasses import asdict, dataclass

import numpy as np

from ..errors import InputError
from ._colour_kernel import convert

# FFmpeg's enum values (libavutil/pixfmt.h), by the names ffprobe prints.
TRANSFERS = {
    1: "bt709",
    2: "unknown",
    4: "gamma22",
    5: "gamma28",
    6: "smpte170m",
    7: "smpte240m",
    8: "linear",
    13: "iec61966-2-1",
    14: "bt2020-10",
    15: "bt2020-12",
    16: "smpte2084",
    18: "arib-std-b67",
}
PRIMARIES = {
    1: "bt709",
    2: "unknown",
    4: "bt470m",
    5: "bt470bg",
    6: "smpte170m",
    7: "smpte240m",
    9: "bt2020",
    11: "smpte431",
    12: "smpte432",
}
MATRICES = {
    0: "gbr",
    1: "bt709",
    2: "unknown",
    4: "fcc",
    5: "bt470bg",
    6: "smpte170m",
    7: "smpte240m",
    9: "bt2020nc",
    10: "bt2020c",
    14: "ictcp",
}
RANGES = {0: "unknown", 1: "tv", 2: "pc"}
HDR_TRANSFERS = ("smpte2084", "arib-std-b67")
# The matrices swscale converts with (PyAV's names), by the stream's matrix.
_SWS_MATRIX = {
    "bt709": "ITU709",
    "bt470bg": "ITU601",
    "smpte170m": "SMPTE170M",
    "smpte240m": "SMPTE240M",
    "fcc": "FCC",
    "bt2020nc": "BT2020",
}

HDR_REFERENCE_WHITE_NITS = 203.0  # ITU-R BT.2408
HLG_DISPLAY_PEAK_NITS = 1000.0  # BT.2100's reference HLG display
PQ_DEFAULT_PEAK_NITS = 1000.0  # HDR10 masters at 1000 cd/m2 when the stream carries no peak
KNEE = 0.9  # of SDR white: the roll-off starts here
SDR_GAMMA = 2.4  # BT.1886
# ITU-R BT.2087: linear BT.2020 RGB -> linear BT.709 RGB
BT2020_TO_BT709 = np.array(
    [[1.6605, -0.5876, -0.0728], [-0.1246, 1.1329, -0.0083], [-0.0182, -0.1006, 1.1187]], np.float32
)
CONVERSION = (
    "BT.2100 EOTF (HLG: 1000 cd/m2 display, gamma 1.2), BT.2408 reference white 203 cd/m2 -> SDR white, "
    "BT.2087 primaries, Mobius roll-off above 0.9 on max(RGB), BT.1886 gamma 2.4, 8-bit BT.709"
)


@dataclass(frozen=True)
class ColourTags:
    """What a stream declares, and what the decoder uses where it declares nothing."""

    transfer: str
    primaries: str
    matrix: str
    range: str
    matrix_used: str
    range_used: str
    peak_nits: float | None = None  # mastering display peak (PQ), when the stream carries it

    @property
    def hdr(self) -> bool:
        return self.transfer in HDR_TRANSFERS

    def record(self) -> dict:
        """For frames.json, scene.json and the report."""
        out = {k: v for k, v in asdict(self).items() if v is not None}
        out["hdr"] = self.hdr
        out["published"] = (
            f"SDR BT.709 converted from {self.transfer} ({CONVERSION})"
            if self.hdr
            else f"as decoded ({self.matrix_used} matrix, {self.range_used} range)"
        )
        return out


def _name(table: dict, value) -> str:
    try:
        return table.get(int(value), f"other-{int(value)}")
    except (TypeError, ValueError):
        return "unknown"


def guessed_matrix(width: int, height: int) -> str:
    """The matrix of an untagged stream: BT.709 for HD, BT.601 (SMPTE 170M) for SD, as players
    and zimg guess (a frame taller than 576 lines or wider than 1024 pixels is HD)."""
    return "bt709" if height > 576 or width > 1024 else "smpte170m"


def read_tags(frame, codec_context=None) -> ColourTags:
    """The tags of a decoded frame, the codec context's where the frame says nothing."""

    def pick(attr: str, table: dict) -> str:
        value = _name(table, getattr(frame, attr, 2))
        if value in ("unknown",) and codec_context is not None:
            value = _name(table, getattr(codec_context, attr, 2))
        return value

    transfer, primaries = pick("color_trc", TRANSFERS), pick("color_primaries", PRIMARIES)
    matrix, colour_range = pick("colorspace", MATRICES), pick("color_range", RANGES)
    used = matrix if matrix in _SWS_MATRIX else guessed_matrix(frame.width, frame.height)
    return ColourTags(
        transfer,
        primaries,
        matrix,
        colour_range,
        used,
        colour_range if colour_range != "unknown" else "tv",
        _mastering_peak(frame),
    )


def _mastering_peak(frame) -> float | None:
    for data in getattr(frame, "side_data", ()) or ():
        if "MASTERING_DISPLAY" in str(getattr(data, "type", "")).upper():
            try:
                return float(data.max_luminance)
            except (AttributeError, TypeError, ValueError):
                return None
    return None


def has_dolby_vision(frame) -> bool:
    return any("DOVI" in str(getattr(d, "type", "")).upper() for d in getattr(frame, "side_data", ()) or ())


def check_supported(tags: ColourTags, dolby_vision: bool, path) -> None:
    """Refuse, with one line, what the conversion cannot map faithfully."""
    if dolby_vision and tags.transfer not in HDR_TRANSFERS + ("bt709", "smpte170m", "iec61966-2-1"):
        raise InputError(
            "Dolby Vision without a compatible base layer (profile 5: IPTPQc2, no HLG, PQ or SDR "
            "base) cannot be converted",
            path=path,
            hint="record with HDR off or in a compatible mode (iPhones: HLG, profile 8.4), or export "
            "the video as HDR10 or SDR first",
        )
    if tags.hdr and tags.matrix in ("bt2020c", "ictcp"):
        raise InputError(
            f"HDR with the {tags.matrix} matrix (constant luminance or ICtCp) is not supported",
            path=path,
            hint="export the video with the BT.2020 non-constant-luminance matrix",
        )
    if tags.hdr and tags.primaries not in ("bt2020", "unknown"):
        raise InputError(
            f"HDR ({tags.transfer}) with {tags.primaries} primaries is not supported",
            path=path,
            hint="export the video with BT.2020 primaries, or as SDR",
        )


def swscale_matrix(tags: ColourTags) -> str:
    return _SWS_MATRIX[tags.matrix_used]


# -- BT.2100 transfer functions -------------------------------------------------------------------

_PQ_M1, _PQ_M2 = 2610 / 16384, 2523 / 4096 * 128
_PQ_C1, _PQ_C2, _PQ_C3 = 3424 / 4096, 2413 / 4096 * 32, 2392 / 4096 * 32
_HLG_A = 0.17883277
_HLG_B = 1 - 4 * _HLG_A
_HLG_C = 0.5 - _HLG_A * np.log(4 * _HLG_A)
_BT2020_LUMA = np.array([0.2627, 0.6780, 0.0593], np.float32)


def pq_eotf(signal: np.ndarray) -> np.ndarray:
    """PQ signal in [0, 1] -> display light in cd/m2."""
    p = np.power(np.clip(signal, 0, 1), 1 / _PQ_M2)
    return 10000.0 * np.power(np.maximum(p - _PQ_C1, 0) / (_PQ_C2 - _PQ_C3 * p), 1 / _PQ_M1)


def hlg_inverse_oetf(signal: np.ndarray) -> np.ndarray:
    """HLG signal in [0, 1] -> normalised scene light in [0, 1]."""
    e = np.clip(signal, 0, 1)
    low = e * e / 3
    high = (np.exp((np.maximum(e, 0.5) - _HLG_C) / _HLG_A) + _HLG_B) / 12
    return np.where(e <= 0.5, low, high)


def mobius(x: np.ndarray, peak: float, knee: float = KNEE) -> np.ndarray:
    """The Mobius roll-off: identity up to `knee`, then a smooth curve that reaches 1 at `peak`
    (x and peak relative to SDR white)."""
    if peak <= 1.0:
        return np.minimum(x, 1.0)
    a, b = _mobius_coefficients(peak, knee)
    rolled = (b * b + 2 * b * knee + knee * knee) / (b - a) * (x + a) / (x + b)
    return np.where(x <= knee, x, np.minimum(rolled, 1.0))


@functools.lru_cache(maxsize=4)
def _signal_table(transfer: str) -> np.ndarray:
    """65536 entries, one per 16-bit code of a channel: PQ -> display light relative to SDR
    white; HLG -> normalised scene light (the OOTF, which mixes the channels, comes after).
    The transfer functions are per channel: a table lookup replaces a power or an exp per
    sample (0.44 s a 1080p frame in numpy, most of a 4K HDR video's extra time)."""
    e = np.arange(65536, dtype=np.float64) / 65535.0
    if transfer == "smpte2084":
        return (pq_eotf(e) / HDR_REFERENCE_WHITE_NITS).astype(np.float32)
    return hlg_inverse_oetf(e).astype(np.float32)


_ENCODE_STEPS = 1 << 18


@functools.lru_cache(maxsize=1)
def _encode_table() -> np.ndarray:
    """Relative display light in [0, 1], in 2^18 steps -> the 8-bit SDR signal (inverse BT.1886):
    fine enough that the first step above black is 1.4 codes."""
    x = np.arange(_ENCODE_STEPS + 1, dtype=np.float64) / _ENCODE_STEPS
    return np.clip(np.rint(np.power(x, 1 / SDR_GAMMA) * 255.0), 0, 255).astype(np.uint8)


def hdr_to_sdr(signal_rgb: np.ndarray, tags: ColourTags) -> np.ndarray:
    """Non-linear BT.2020 R'G'B' (uint16 full scale, as swscale's rgb48) -> SDR BT.709 RGB uint8.

    One compiled loop visits each pixel once (numba, no fastmath, no parallel loop: the same
    bytes on any machine load): table lookups for the per-channel transfer and the final gamma,
    the OOTF, the primaries, the roll-off. In numpy the same steps took 0.44 s a 1080p frame
    (0.08 in cache-sized bands with cv2.transform), most of a 4K HDR video's extra time."""

    hlg = tags.transfer != "smpte2084"
    peak = HLG_DISPLAY_PEAK_NITS if hlg else (tags.peak_nits or PQ_DEFAULT_PEAK_NITS)
    peak_rel = peak / HDR_REFERENCE_WHITE_NITS
    out = np.empty(signal_rgb.shape, np.uint8)
    convert(
        np.ascontiguousarray(signal_rgb),
        _signal_table(tags.transfer),
        hlg,
        _BT2020_LUMA.astype(np.float64),
        _ootf_table(),
        BT2020_TO_BT709.astype(np.float64),
        KNEE,
        peak_rel,
        _rolloff_table(peak_rel),
        _encode_table(),
        _ENCODE_STEPS,
        out,
    )
    return out


@functools.lru_cache(maxsize=4)
def _rolloff_table(peak_rel: float) -> np.ndarray:
    """max(R, G, B) from the knee to the peak, in 2^18 steps -> the factor `mobius` scales the
    pixel by (above the peak the curve is 1: the factor is 1 / max)."""
    top = KNEE + (peak_rel - KNEE) * np.arange(_ENCODE_STEPS + 1, dtype=np.float64) / _ENCODE_STEPS
    return mobius(top, peak_rel) / np.maximum(top, 1e-12)


@functools.lru_cache(maxsize=1)
def _ootf_table() -> np.ndarray:
    """HLG scene luminance Ys in [0, 1], in 2^18 steps -> BT.2100's OOTF factor Lw Ys^(gamma - 1)
    relative to SDR white (the reference 1000 cd/m2 display: gamma 1.2)."""
    gamma = 1.2 + 0.42 * np.log10(HLG_DISPLAY_PEAK_NITS / 1000.0)
    ys = np.arange(_ENCODE_STEPS + 1, dtype=np.float64) / _ENCODE_STEPS
    return HLG_DISPLAY_PEAK_NITS / HDR_REFERENCE_WHITE_NITS * np.power(ys, gamma - 1)


def _mobius_coefficients(peak: float, knee: float) -> tuple[float, float]:
    a = -knee * knee * (peak - 1) / (knee * knee - 2 * knee + peak)
    b = (knee * knee - 2 * knee * peak + peak) / (peak - 1)
    return a, b


def sdr_luma_lut(tags: ColourTags) -> np.ndarray:
    """256 entries: the top 8 bits of a 10-bit HDR luma code -> the SDR luma the conversion
    gives a neutral pixel of that code. Sharpness is scored on every decoded frame (30 a
    second) and converting each to SDR would cost 30x the kept frames' conversion; through this
    table the score sees what the SDR frame shows (exactly for neutral colours), so a window's
    sharpest frame is the one the SDR video would give."""
    code = np.arange(256, dtype=np.float32) * 4 + 2  # the middle of the 10-bit codes with these top bits
    signal = (code - 64) / 876 if tags.range_used == "tv" else code / 1023
    grey = np.repeat(np.clip(signal, 0, 1)[:, None], 3, axis=1)
    return hdr_to_sdr((grey * 65535).astype(np.uint16)[None], tags)[0, :, 1]
