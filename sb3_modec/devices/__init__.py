"""
Devices: how long one inference step of a MoDeC policy takes on a given machine.

- :class:`HostDevice` times the real (eager torch) pass on this machine; :class:`RuntimeHostDevice` (``host:onnx``)
  times the deployment runtime's pass (:mod:`sb3_modec.runtime`, ONNX Runtime) on it, or its compiled backend
  (``host:jit``, numba);
- :class:`SimulatedDevice` models the latency from the pass's analytical cost and a :class:`DeviceProfile`
  (packaged profiles: Jetson AGX Orin, Xavier NX, Nano; always labelled simulated);
- :class:`ProfiledDevice` replays (K, latency) samples measured elsewhere.

:func:`load_device` builds any of them from a short specification string. Collecting (K, latency) samples and
fitting the device adapter pi_da (:mod:`sb3_modec.devices.adapter`) on them is in :mod:`sb3_modec.devices.calibration`.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

from sb3_modec.devices.base import Device, PassCost
from sb3_modec.devices.host import HostDevice, RuntimeHostDevice
from sb3_modec.devices.profiled import ProfiledDevice
from sb3_modec.devices.simulated import DeviceProfile, SimulatedDevice

PROFILED_PREFIX = "profiled:"


def available_profiles() -> list[str]:
    """
    Names of the device profiles shipped with the package.

    :return: sorted profile names (file names without ``.yml``)
    """
    folder = resources.files("sb3_modec.devices") / "profiles"
    return sorted(entry.name[: -len(".yml")] for entry in folder.iterdir() if entry.name.endswith(".yml"))


def load_device(spec: str, seed: int = 0) -> Device:
    """
    Build a device from a specification string.

    - ``"host"`` (or ``"host:cuda"``, ``"host:cuda:1"``): time the real eager pass on this machine;
    - ``"host:onnx"`` (or ``"host:onnx:2"`` for 2 intra-op threads): time the deployment runtime's pass on this machine;
    - ``"host:jit"``: time the deployment runtime's compiled backend (numba) on this machine, every method;
    - the name of a packaged profile (see :func:`available_profiles`, e.g. ``"orin"``): simulated device;
    - a path to a YAML profile (``"path/to/my_board.yml"``): simulated device from a user's profile;
    - ``"profiled:path/to/samples.json"``: replay samples saved by
      :func:`sb3_modec.devices.calibration.save_latency_samples` or :meth:`ProfiledDevice.save`.

    :param spec: the specification
    :param seed: seed of the jitter (simulated) or of the draws (profiled); unused by the host
    :return: the device
    """
    if spec == "host":
        return HostDevice()
    if spec == "host:onnx" or spec.startswith("host:onnx:"):
        threads = spec[len("host:onnx:") :] if spec != "host:onnx" else "1"
        if not threads.isdigit() or int(threads) < 1:
            raise ValueError(f"device {spec!r}: the thread count after 'host:onnx:' must be a positive integer")
        return RuntimeHostDevice(threads=int(threads))
    if spec == "host:jit":
        return RuntimeHostDevice(backend="compiled")
    if spec.startswith("host:"):
        return HostDevice(torch_device=spec[len("host:") :])
    if spec.startswith(PROFILED_PREFIX):
        path = Path(spec[len(PROFILED_PREFIX) :])
        if not path.is_file():
            raise ValueError(f"profiled device file not found: {path}")
        return ProfiledDevice.load(path, seed=seed)
    if spec in available_profiles():
        with resources.as_file(resources.files("sb3_modec.devices") / "profiles" / f"{spec}.yml") as path:
            return SimulatedDevice(DeviceProfile.from_yaml(path), seed=seed)
    if spec.endswith((".yml", ".yaml")):
        if not Path(spec).is_file():
            raise ValueError(f"device profile file not found: {spec}")
        return SimulatedDevice(DeviceProfile.from_yaml(spec), seed=seed)
    raise ValueError(
        f"unknown device {spec!r}: expected 'host', 'host:onnx', 'host:jit', 'host:cuda', one of the packaged profiles "
        f"{available_profiles()}, a path to a .yml profile, or '{PROFILED_PREFIX}<samples.json>'"
    )


__all__ = [
    "Device",
    "DeviceProfile",
    "HostDevice",
    "PassCost",
    "ProfiledDevice",
    "RuntimeHostDevice",
    "SimulatedDevice",
    "available_profiles",
    "load_device",
]
