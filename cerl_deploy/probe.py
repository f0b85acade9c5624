"""The probe set: a model's faithfulness checked on the machine where it runs.

An int8 model can be faithful on the CPU that exported it and not on another one (onnxruntime's
x86 int8 kernels saturate on CPUs without VNNI unless the weights use 7 bits). So ``cerl-export``
puts a few dozen calibration images into the bundle (member ``probe.npz``) together with the
fp32 model's p(true) on them, and :meth:`cerl_deploy.Runtime.load` runs the bundled model on those
images (one batched call, a few milliseconds) and compares the greedy decisions (p >= 0.5).

``probe.npz`` is a numpy ``.npz`` (read without pickle, each array's header checked before its data)
holding exactly two arrays:

| array | dtype | shape |
|---|---|---|
| ``images`` | uint8 | ``[N, H, W, 3]``, the model's input: H = W = ``cerl.image_size``, or ``cerl.resize``'s ``from`` |
| ``probs`` | float32 | ``[N, V]``: the fp32 model's p(true), column = vocabulary position |

The agreement threshold is the bundle's ``info.probe.min_agreement`` (the exporter's
``--min-agreement``), else :data:`DEFAULT_MIN_AGREEMENT`. What a shortfall does is the policy:
``"refuse"`` (default: :class:`ProbeError`), ``"warn"`` (:class:`ProbeWarning`, then load) or
``"off"`` (no check).
"""

from __future__ import annotations

import io
import warnings
import zipfile
from dataclasses import asdict, dataclass
from time import perf_counter

import numpy as np

from cerl_deploy.condition_model import ConditionModel, ModelError
from cerl_deploy.cpu import cpu_info, describe_cpu
from cerl_deploy.errors import CerlError
from cerl_deploy.executor import decisions

POLICIES = ("refuse", "warn", "off")
DEFAULT_MIN_AGREEMENT = 0.99
MAX_PROBE_IMAGES = 1024
ARRAYS = ("images", "probs")


class ProbeError(ModelError):
    """A bundled model that is not faithful on this machine (or a probe set that cannot be read)."""


class ProbeWarning(UserWarning):
    """Issued instead of :class:`ProbeError` under ``probe="warn"``."""


@dataclass(frozen=True)
class ProbeSet:
    images: np.ndarray
    probs: np.ndarray

    def to_bytes(self) -> bytes:
        buf = io.BytesIO()
        np.savez_compressed(buf, images=np.ascontiguousarray(self.images, np.uint8),
                            probs=np.ascontiguousarray(self.probs, np.float32))
        return buf.getvalue()

    @classmethod
    def from_bytes(cls, data: bytes, source: str, *, image_size: int | tuple[int, int], vocab_size: int) -> "ProbeSet":
        """Parse and validate a ``probe.npz`` member; any problem is one :class:`ProbeError` line.

        ``image_size``: the side of the model's square input, or its ``(H, W)``. Each array's header is checked against the expected dtype and shape *before* its data is
        read, so a hostile header cannot make the reader allocate more than the shapes allow.
        """
        try:
            with zipfile.ZipFile(io.BytesIO(data)) as zf:
                names = sorted(zf.namelist())
                if names != sorted(a + ".npy" for a in ARRAYS):
                    raise ProbeError(f"{source}: holds {names}; expected exactly the arrays {list(ARRAYS)}")
                h, w = (image_size, image_size) if isinstance(image_size, int) else image_size
                images = _read_array(zf, "images", np.uint8, (None, h, w, 3), source)
                probs = _read_array(zf, "probs", np.float32, (len(images), vocab_size), source)
        except ProbeError:
            raise
        except (ValueError, OSError, EOFError, zipfile.BadZipFile, zipfile.LargeZipFile, NotImplementedError) as exc:
            raise ProbeError(f"{source}: not a readable .npz of plain arrays ({_first_line(exc)})") from None
        if not np.isfinite(probs).all() or probs.min() < 0 or probs.max() > 1:
            raise ProbeError(f"{source}: 'probs' must be probabilities in [0, 1]")
        return cls(images, probs)


def _read_array(zf: zipfile.ZipFile, name: str, dtype, shape: tuple, source: str) -> np.ndarray:
    """One ``.npy`` member of known dtype and shape (``None``: 1..MAX_PROBE_IMAGES), header first."""
    fmt = np.lib.format
    with zf.open(name + ".npy") as fh:
        version = fmt.read_magic(fh)
        if version == (1, 0):
            got_shape, fortran, got_dtype = fmt.read_array_header_1_0(fh)
        elif version == (2, 0):
            got_shape, fortran, got_dtype = fmt.read_array_header_2_0(fh)
        else:
            raise ProbeError(f"{source}: '{name}': unsupported .npy version {version}")
        fits = (len(got_shape) == len(shape) and all(
            (1 <= g <= MAX_PROBE_IMAGES) if want is None else g == want for g, want in zip(got_shape, shape)))
        if got_dtype != np.dtype(dtype) or fortran or not fits:
            want = ", ".join(f"1..{MAX_PROBE_IMAGES}" if w is None else str(w) for w in shape)
            raise ProbeError(f"{source}: '{name}' is {got_dtype}{list(got_shape)}"
                             f"{' (Fortran order)' if fortran else ''}; expected {np.dtype(dtype)}[{want}]")
        count = int(np.prod(got_shape))
        raw = fh.read(count * got_dtype.itemsize)
    if len(raw) != count * got_dtype.itemsize:
        raise ProbeError(f"{source}: '{name}': truncated data")
    return np.frombuffer(raw, dtype=got_dtype).reshape(got_shape)


@dataclass
class ProbeReport:
    """The bundled model's decisions against the reference ones, on this machine."""

    samples: int
    pairs: int
    agreeing: int
    max_abs_diff: float
    min_agreement: float
    precision: str
    cpu: str
    milliseconds: float

    @property
    def agreement(self) -> float:
        return self.agreeing / self.pairs

    @property
    def passed(self) -> bool:
        return self.agreement >= self.min_agreement

    def line(self) -> str:
        verdict = "ok" if self.passed else f"BELOW the {100 * self.min_agreement:.2f}% threshold"
        return (f"probe set: {self.precision} decisions agree with fp32 on {100 * self.agreement:.2f}% "
                f"({self.agreeing}/{self.pairs}, {self.samples} images, max |dp| {self.max_abs_diff:.4f}) "
                f"on {self.cpu}: {verdict} ({self.milliseconds:.1f} ms)")

    def to_dict(self) -> dict:
        return {**asdict(self), "agreement": self.agreement, "passed": self.passed}


def check_probe(model: ConditionModel, probe: ProbeSet, *, min_agreement: float) -> ProbeReport:
    """Run ``model`` on the probe images (one call) and compare decisions at p >= 0.5."""
    t0 = perf_counter()
    p = model.run(np.ascontiguousarray(probe.images))
    ms = 1000 * (perf_counter() - t0)
    agreeing = int((decisions(p) == decisions(probe.probs)).sum())
    diff = np.abs(p - probe.probs)
    return ProbeReport(samples=len(probe.images), pairs=int(p.size), agreeing=agreeing,
                       max_abs_diff=float(np.nanmax(diff)) if diff.size else 0.0, min_agreement=min_agreement,
                       precision=model.metadata.precision, cpu=describe_cpu(), milliseconds=ms)


def enforce(report: ProbeReport, policy: str, source: str, exported_on: str | None = None) -> None:
    """Raise (``refuse``) or warn (``warn``) when the report falls short."""
    if report.passed or policy == "off":
        return
    where = f"; it was checked on {exported_on} at export" if exported_on else ""
    message = (f"{source}: the {report.precision} model is not faithful on this CPU: its decisions agree with the "
               f"fp32 model's on {100 * report.agreement:.2f}% of the bundled probe set ({report.agreeing}/"
               f"{report.pairs}), below {100 * report.min_agreement:.2f}% on {report.cpu}{where}")
    if policy == "warn":
        warnings.warn(message, ProbeWarning, stacklevel=3)
        return
    raise ProbeError(message + "; re-export on this CPU, use the fp32 model, or load with probe='warn'")


def check_policy(policy: str) -> str:
    if policy not in POLICIES:
        raise CerlError(f"unknown probe policy {policy!r}; expected one of {', '.join(POLICIES)}")
    return policy


def min_agreement_of(info: dict, source: str) -> float:
    """The threshold a bundle asks for (``info.probe.min_agreement``), validated."""
    probe = info.get("probe", {})
    if not isinstance(probe, dict):
        raise ProbeError(f"{source}: manifest.json: info.probe must be an object, got {type(probe).__name__}")
    value = probe.get("min_agreement", DEFAULT_MIN_AGREEMENT)
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0 <= value <= 1:
        raise ProbeError(f"{source}: manifest.json: info.probe.min_agreement must be a number in [0, 1], got {value!r}")
    return float(value)


def this_cpu() -> dict:
    """The CPU record stored with an int8 model (see :func:`cerl_deploy.cpu.cpu_info`)."""
    import onnxruntime

    return {**cpu_info(), "onnxruntime": onnxruntime.__version__}


def _first_line(exc: BaseException) -> str:
    lines = str(exc).strip().splitlines()
    return lines[0][:300] if lines else type(exc).__name__


__all__ = ["DEFAULT_MIN_AGREEMENT", "POLICIES", "ProbeError", "ProbeReport", "ProbeSet", "ProbeWarning",
           "check_policy", "check_probe", "enforce", "min_agreement_of", "this_cpu"]
