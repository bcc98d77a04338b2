"""onnxruntime sessions as every backend opens them: quiet, CPU fallback, fixed thread settings."""

from __future__ import annotations

from pathlib import Path

from ..parallel import resolve_threads


def quiet_options():
    import onnxruntime as ort

    options = ort.SessionOptions()
    # fatal only: a model that fails to load is said by the exception, which the caller turns
    # into one line; onnxruntime's own coloured error line before it would say it twice
    options.log_severity_level = 4
    return options


def chosen_providers(providers: tuple[str, ...]) -> list[str]:
    """The providers a session asked for `providers` runs with: those onnxruntime has, in the
    order asked, and the CPU last (the fallback for what a GPU provider cannot run)."""
    import onnxruntime as ort

    available = set(ort.get_available_providers())
    chosen = [p for p in providers if p in available] or ["CPUExecutionProvider"]
    if "CPUExecutionProvider" not in chosen:
        chosen.append("CPUExecutionProvider")
    return chosen


def device_in_use(providers: tuple[str, ...]) -> str:
    """`cuda` when a session asked for `providers` runs on onnxruntime's CUDA provider, else `cpu`."""
    return "cuda" if chosen_providers(providers)[0] == "CUDAExecutionProvider" else "cpu"


def session(
    path: Path | None,
    providers: tuple[str, ...] = ("CPUExecutionProvider",),
    model_bytes: bytes | None = None,
    threads: int = -1,
):
    """An onnxruntime session; CUDA first when asked for and available, always CPU as fallback.
    threads -1: all cores (COLMAP's settings: sequential execution, one inter-op thread)."""
    import onnxruntime as ort

    chosen = chosen_providers(providers)
    options = quiet_options()
    options.intra_op_num_threads = resolve_threads(threads)
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    # Flush subnormal floats to zero: LightGlue's attention underflows into them (its third
    # layer took 2.5x the time of the others on a sacre_coeur pair), and x86 arithmetic on
    # subnormals is ~100x slower. Values below 1.2e-38 change no match (tested) and no mask.
    options.add_session_config_entry("session.set_denormal_as_zero", "1")
    # No busy-waiting after a run: each session owns a pool of intra-op threads that spins
    # for a while when a run ends, and a pipeline runs several sessions in turn (YOLO then
    # CenterFace on every image, LightGlue's stage graphs on every pair), whose threads then
    # share the cores with the last one's spinning. YOLOv5s-seg then CenterFace on a 1080p
    # frame, 2 cores: 0.177 s spinning, 0.109 s stopped after each run (0.115 s never spinning,
    # which also slows each run's own operators).
    options.add_session_config_entry("session.force_spinning_stop", "1")
    return ort.InferenceSession(model_bytes if model_bytes is not None else str(path), options, providers=chosen)
