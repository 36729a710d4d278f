"""The files a scene names, checked before anything is read or computed.

A scene names its CT or phases, label and region images, an E map and a waveform CSV.
:func:`check_scene_files` checks every one of them at once, before the commands build the
model (a missing E map was found only after the CT was read and segmented; a broken
waveform CSV only after the solves): each file exists, and the waveform CSV is read and
checked as the cycle will read it (:func:`voxlung.scene.breathing.csv_waveform`).
"""

from __future__ import annotations

from pathlib import Path

from voxlung.scene.breathing import csv_waveform
from voxlung.scene.spec import Scene, SceneError

__all__ = ["check_scene_files", "scene_files"]


def scene_files(scene: Scene) -> dict[str, Path]:
    """``{scene key: resolved path}`` of every file the scene names (resolved against the
    scene file's folder; ``data:NAME`` looked up in the sample-data folders)."""
    v, lab, mat, load = scene.volume, scene.labels, scene.material, scene.loading
    named: dict[str, str | None] = {}
    if v.source == "ct":
        named["volume.ct"] = v.ct
    if v.source == "4dct":
        named.update({f"volume.phases[{i}]": p for i, p in enumerate(v.phases)})
    if lab.source == "file":
        named["labels.file"] = lab.file
        named["labels.regions_file"] = lab.regions_file
    if mat.E == "map":
        named["material.E_map"] = mat.E_map
    if load.waveform == "csv":
        named["loading.waveform_csv"] = load.waveform_csv
    return {k: scene.path(p) for k, p in named.items() if p}


def check_scene_files(scene: Scene) -> dict[str, Path]:
    """Check every file the scene names before any work (see the module docstring).

    Returns
    -------
    dict
        :func:`scene_files`.

    Raises
    ------
    SceneError
        A file (or DICOM folder, for the CT and phases) is missing, naming its key; the
        waveform CSV's errors (:class:`~voxlung.errors.InputError`) name the file and line.
    """
    files = scene_files(scene)
    for key, path in files.items():
        dicom_ok = key.startswith("volume.") and path.is_dir()
        if not (path.is_file() or dicom_ok):
            raise SceneError(f"{key} = {str(path)!r}: no such file"
                             + (" or DICOM folder" if key.startswith("volume.") else "")
                             + " (paths resolve against the scene file's folder)")
    if "loading.waveform_csv" in files:
        csv_waveform(files["loading.waveform_csv"], period_s=scene.time.period_s)
    return files
