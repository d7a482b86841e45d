"""The manifest of an exported runtime folder: what the folder holds and which runtime loads it (numpy only).

Every exported folder (MoDeC's and the baselines') has one ``manifest.json``, a versioned JSON file
(:func:`sb3_modec.common.json_files.write_json_file`) whose ``method`` names the runtime that loads it
(:data:`METHODS`; a folder without one is MoDeC's, as exported before the baselines had runtimes).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Union

from sb3_modec.common.json_files import read_json_file

MANIFEST_FILE = "manifest.json"
MANIFEST_FORMAT = "sb3-modec-runtime"
MANIFEST_VERSION = 3  # 2: templates laid out by sb3_modec.nets.deployed_pass; 3: their slots and indices are inputs
#: The methods with a runtime, as the manifest's ``method`` names them (``train.py --algo``)
METHODS = ("modec", "dsnet", "rlaa", "d2nn", "drnet")


def manifest_method(manifest: dict) -> str:
    """The method whose runtime loads a manifest's folder (``"modec"`` where the manifest names none)."""
    return str(manifest.get("method", "modec"))


def read_manifest(folder: Union[str, Path], methods: Sequence[str] = METHODS) -> dict:
    """
    Read an exported folder's manifest, with a clear ``ValueError`` for a missing, foreign or corrupt one, or one of
    another method than ``methods``.

    :param folder: The folder written by ``python -m sb3_modec export``
    :param methods: The methods accepted (a runtime's own)
    """
    folder = Path(folder)
    path = folder / MANIFEST_FILE
    if not folder.is_dir():
        raise ValueError(f"exported runtime folder not found: {folder}")
    if not path.is_file():
        raise ValueError(f"{folder} is not an exported MoDeC runtime folder: it has no {MANIFEST_FILE}")
    try:
        manifest = read_json_file(path, MANIFEST_FORMAT, MANIFEST_VERSION, "MoDeC runtime manifest")
    except (OSError, UnicodeDecodeError, ValueError) as error:  # json.JSONDecodeError is a ValueError
        raise ValueError(f"{path}: not a readable MoDeC runtime manifest ({error})") from error
    method = manifest_method(manifest)
    if method not in methods:
        raise ValueError(
            f"{folder} is the export of a {method} model; this runtime loads {list(methods)} "
            "(sb3_modec.runtime.load_runtime picks the runtime of any export)"
        )
    return manifest


def check_contents(folder: Union[str, Path], manifest: dict, required_keys: Sequence[str], files: Sequence[str]) -> None:
    """
    A ``ValueError`` where the manifest lacks a key or the folder a file it lists.

    :param folder: The folder
    :param manifest: Its manifest (:func:`read_manifest`)
    :param required_keys: Keys the runtime reads
    :param files: Files (relative to the folder) the runtime opens
    """
    folder = Path(folder)
    missing = [key for key in required_keys if key not in manifest]
    if missing:
        raise ValueError(f"{folder / MANIFEST_FILE}: the manifest lacks the keys {missing}")
    absent = [name for name in files if not (folder / name).is_file()]
    if absent:
        raise ValueError(
            f"{folder}: files listed by the manifest are missing: {absent[:5]}{' ...' if len(absent) > 5 else ''}"
        )
