"""The ICT Face Model (USC ICT-FaceKit, MIT licence): its face region, in millimetres.

facefactor never ships the model. It reads it from a path given by the user:

- the converted ``ict_face.npz`` (keys as in its README: neutral, faces, identity_modes,
  expression_modes, expression_names, landmarks68, narrow_vertex_count, narrow_face_count), or
- a clone of the public ICT-FaceKit repository: its ``FaceXModel/`` folder holds
  ``generic_neutral_mesh.obj``, ``identity000.obj`` ... ``identity099.obj`` (the neutral moved by
  one standard deviation of each identity mode) and one OBJ per ARKit expression shape
  (``browDown_L.obj``, ...). Coordinates there are centimetres; we keep the face region
  (vertices 0..9408, polygons 0..9229, quads split by the fan rule (0, 1, 2), (0, 2, 3)) and
  convert to millimetres. Both paths give the same arrays (tested).

``find_ict(path=None)`` resolves the location: the argument, else ``$FACEFACTOR_ICT``, else
``../shared/data/ict-face/ict_face.npz`` beside the checkout.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import tempfile
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

__all__ = ["ICTModel", "load_ict", "find_ict", "fetch_ict", "ICT_REPOSITORY", "FACS_TO_ICT"]

ICT_REPOSITORY = "https://github.com/ICT-VGL/ICT-FaceKit"

#: Face region of the full ICT head: these many leading vertices and polygons.
_FACE_VERTICES = 9409
_FACE_POLYGONS = 9230
_NARROW_VERTICES = 6706
_NARROW_FACES = 13120
_CM_TO_MM = 10.0

#: FACS action units -> ICT (ARKit) expression shapes, from the ICT-FaceKit documentation.
FACS_TO_ICT: dict[str, tuple[str, ...]] = {
    "AU1": ("browInnerUp_L", "browInnerUp_R"),
    "AU2": ("browOuterUp_L", "browOuterUp_R"),
    "AU4": ("browDown_L", "browDown_R"),
    "AU5": ("eyeWide_L", "eyeWide_R"),
    "AU6": ("cheekSquint_L", "cheekSquint_R"),
    "AU7": ("eyeSquint_L", "eyeSquint_R"),
    "AU9": ("noseSneer_L", "noseSneer_R"),
    "AU10": ("mouthShrugUpper",),
    "AU11": ("mouthUpperUp_L", "mouthUpperUp_R"),
    "AU12": ("mouthSmile_L", "mouthSmile_R"),
    "AU14": ("mouthDimple_L", "mouthDimple_R"),
    "AU15": ("mouthFrown_L", "mouthFrown_R"),
    "AU16": ("mouthLowerDown_L", "mouthLowerDown_R"),
    "AU17": ("mouthShrugLower",),
    "AU18": ("mouthPucker",),
    "AU20": ("mouthStretch_L", "mouthStretch_R"),
    "AU22": ("mouthFunnel",),
    "AU24": ("mouthPress_L", "mouthPress_R"),
    "AU26": ("jawOpen",),  # jaw drop: a partial jaw opening
    "AU27": ("jawOpen",),
    "AU28": ("mouthRollLower", "mouthRollUpper"),
    "AU29": ("jawForward",),
    "AU30L": ("jawLeft",),
    "AU30R": ("jawRight",),
    "AU33": ("cheekPuff_L", "cheekPuff_R"),
    "AU45": ("eyeBlink_L", "eyeBlink_R"),
}


@dataclass(frozen=True)
class ICTModel:
    """The ICT face region as arrays (float64, millimetres).

    Attributes:
        neutral: (V, 3) the generic neutral face.
        faces: (F, 3) int64 triangles.
        identity_modes: (100, V, 3) offsets from ``neutral``, scaled by their standard deviation.
        expression_modes: (53, V, 3) offsets from ``neutral`` at full strength (weight 1).
        expression_names: ARKit names of the expression shapes.
        landmarks: (68,) int64 vertex indices (Multi-PIE order).
        region: "narrow" (6,706 vertices) or "full" (9,409).
    """

    neutral: np.ndarray
    faces: np.ndarray
    identity_modes: np.ndarray
    expression_modes: np.ndarray
    expression_names: tuple[str, ...]
    landmarks: np.ndarray
    region: str = "full"

    @property
    def num_vertices(self) -> int:
        return int(self.neutral.shape[0])

    def narrow(self) -> "ICTModel":
        """The narrow face area: vertices 0..6705 and the first 13,120 triangles."""
        if self.region == "narrow":
            return self
        faces = self.faces[:_NARROW_FACES]
        if faces.max() >= _NARROW_VERTICES:
            raise ValueError("ICT data: the first 13120 triangles use vertices beyond the narrow area")
        if self.landmarks.max() >= _NARROW_VERTICES:
            raise ValueError("ICT data: a landmark lies outside the narrow area")
        V = _NARROW_VERTICES
        return replace(self, neutral=self.neutral[:V], faces=faces, identity_modes=self.identity_modes[:, :V],
                       expression_modes=self.expression_modes[:, :V], region="narrow")

    def expression_index(self, name: str) -> int:
        try:
            return self.expression_names.index(name)
        except ValueError:
            raise ValueError(f"ICT has no expression shape {name!r}") from None


def find_ict(path: str | os.PathLike | None = None) -> Path:
    """Where the ICT data is: ``path``, else ``$FACEFACTOR_ICT``, else the shared default."""
    if path is None:
        path = os.environ.get("FACEFACTOR_ICT")
    if path is None:
        default = Path(__file__).resolve().parents[3].parent / "shared" / "data" / "ict-face" / "ict_face.npz"
        if default.is_file():
            return default
        raise FileNotFoundError(
            "ICT face model not found: pass --ict PATH (ict_face.npz or an ICT-FaceKit clone), set "
            "FACEFACTOR_ICT, or download it with `facefactor data fetch-ict DEST`")
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"ICT face model not found at {path}")
    return path


def load_ict(path: str | os.PathLike | None = None, region: str = "narrow") -> ICTModel:
    """Load the ICT face region from an npz file or an ICT-FaceKit clone.

    Args:
        path: ict_face.npz, an ICT-FaceKit clone, or its FaceXModel folder (see ``find_ict``).
        region: "narrow" (6,706 vertices) or "full" (9,409 vertices).
    """
    if region not in ("narrow", "full"):
        raise ValueError(f"region must be 'narrow' or 'full', got {region!r}")
    path = find_ict(path)
    model = _load_npz(path) if path.is_file() else _load_facekit(path)
    return model.narrow() if region == "narrow" else model


def _load_npz(path: Path) -> ICTModel:
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
    except (OSError, ValueError) as err:
        raise ValueError(f"{path}: not a readable ICT npz file ({err})") from None
    required = ("neutral", "faces", "identity_modes", "expression_modes", "expression_names", "landmarks68")
    missing = [k for k in required if k not in arrays]
    if missing:
        raise ValueError(f"{path}: ICT npz lacks {', '.join(missing)}")
    model = ICTModel(
        neutral=arrays["neutral"].astype(np.float64),
        faces=arrays["faces"].astype(np.int64),
        identity_modes=arrays["identity_modes"].astype(np.float64),
        expression_modes=arrays["expression_modes"].astype(np.float64),
        expression_names=tuple(str(n) for n in arrays["expression_names"]),
        landmarks=arrays["landmarks68"].astype(np.int64),
    )
    _check(model, path)
    return model


def _facekit_dir(path: Path) -> Path:
    for candidate in (path / "FaceXModel", path):
        if (candidate / "generic_neutral_mesh.obj").is_file():
            return candidate
    raise FileNotFoundError(f"{path}: not an ICT-FaceKit clone (no FaceXModel/generic_neutral_mesh.obj)")


def _read_face_region(path: Path) -> tuple[np.ndarray, np.ndarray]:
    from facefactor.io import read_mesh

    mesh = read_mesh(path)
    if mesh.vertices.shape[0] < _FACE_VERTICES:
        raise ValueError(f"{path}: {mesh.vertices.shape[0]} vertices, expected at least {_FACE_VERTICES}")
    return mesh.vertices[:_FACE_VERTICES] * _CM_TO_MM, mesh.faces


def _load_facekit(path: Path) -> ICTModel:
    root = _facekit_dir(path)
    neutral_path = root / "generic_neutral_mesh.obj"
    neutral, faces_all = _read_face_region(neutral_path)
    # The OBJ's polygons are quads, fan-split by the reader into 2 triangles each, in order.
    faces = faces_all[: 2 * _FACE_POLYGONS]
    if faces.max() >= _FACE_VERTICES:
        raise ValueError(f"{neutral_path}: the first {_FACE_POLYGONS} polygons use vertices beyond the face region")
    identity_files = sorted(root.glob("identity[0-9][0-9][0-9].obj"))
    if not identity_files:
        raise ValueError(f"{root}: no identityNNN.obj files")
    identity = np.stack([_read_face_region(p)[0] - neutral for p in identity_files])
    names = _expression_names_from_npz_order()
    expression = []
    for name in names:
        p = root / f"{name}.obj"
        if not p.is_file():
            raise FileNotFoundError(f"{root}: expression shape {name}.obj missing")
        expression.append(_read_face_region(p)[0] - neutral)
    landmarks = _facekit_landmarks(root)
    model = ICTModel(neutral=neutral, faces=faces, identity_modes=identity,
                     expression_modes=np.stack(expression), expression_names=tuple(names), landmarks=landmarks)
    _check(model, root)
    return model


def _expression_names_from_npz_order() -> list[str]:
    """The 53 ARKit shapes of ICT-FaceKit in the sorted order the npz uses."""
    singles = ["jawForward", "jawLeft", "jawOpen", "jawRight", "mouthClose", "mouthFunnel", "mouthLeft",
               "mouthPucker", "mouthRight", "mouthRollLower", "mouthRollUpper", "mouthShrugLower",
               "mouthShrugUpper"]
    paired = ["browDown", "browInnerUp", "browOuterUp", "cheekPuff", "cheekSquint", "eyeBlink", "eyeLookDown",
              "eyeLookIn", "eyeLookOut", "eyeLookUp", "eyeSquint", "eyeWide", "mouthDimple", "mouthFrown",
              "mouthLowerDown", "mouthPress", "mouthSmile", "mouthStretch", "mouthUpperUp", "noseSneer"]
    names = singles + [f"{p}_{s}" for p in paired for s in ("L", "R")]
    return sorted(names)


# Multi-PIE 68 landmarks of the ICT topology (vertex indices). ICT-FaceKit lists them in
# FaceXModel/vertex_indices.json under "idx_to_landmark_verts"; a plain text file of 68 indices
# (landmarks68.txt) is accepted too. Not checked here against a real clone (none is available
# to the tests): the converted npz's landmarks may come from another definition.
def _facekit_landmarks(root: Path) -> np.ndarray:
    import json

    index = root / "vertex_indices.json"
    if index.is_file():
        try:
            values = np.asarray(json.loads(index.read_text())["idx_to_landmark_verts"], dtype=np.int64)
        except (ValueError, KeyError, TypeError) as err:
            raise ValueError(f"{index}: no readable 'idx_to_landmark_verts' list ({err})") from None
        if values.shape != (68,):
            raise ValueError(f"{index}: expected 68 landmark vertex indices, got {values.shape}")
        return values
    p = root / "landmarks68.txt"
    if p.is_file():
        values = np.array(p.read_text().split(), dtype=np.int64)
        if values.shape != (68,):
            raise ValueError(f"{p}: expected 68 vertex indices, got {values.shape[0]}")
        return values
    raise FileNotFoundError(f"{root}: no landmark list (vertex_indices.json or landmarks68.txt); "
                            "pass the converted ict_face.npz instead")


def _check(model: ICTModel, where: Path) -> None:
    V = model.neutral.shape[0]
    if model.neutral.shape != (V, 3) or model.identity_modes.shape[1:] != (V, 3) \
            or model.expression_modes.shape[1:] != (V, 3):
        raise ValueError(f"{where}: ICT arrays have inconsistent vertex counts")
    if model.faces.min() < 0 or model.faces.max() >= V:
        raise ValueError(f"{where}: ICT faces index outside 0..{V - 1}")
    if len(model.expression_names) != model.expression_modes.shape[0]:
        raise ValueError(f"{where}: {len(model.expression_names)} expression names for "
                         f"{model.expression_modes.shape[0]} shapes")
    for name, arr in (("neutral", model.neutral), ("identity_modes", model.identity_modes),
                      ("expression_modes", model.expression_modes)):
        if not np.isfinite(arr).all():
            raise ValueError(f"{where}: ICT {name} holds NaN or inf")


def fetch_ict(dest: str | os.PathLike) -> Path:
    """Download ICT-FaceKit (git clone, shallow) into ``dest``; returns ``dest``.

    Needs git and network access to GitHub. The clone is made in a temporary sibling and renamed,
    so an interrupted download leaves nothing at ``dest``.
    """
    dest = Path(dest)
    if dest.exists():
        raise FileExistsError(f"{dest} already exists")
    git = shutil.which("git")
    if git is None:
        raise RuntimeError("fetch-ict needs git on the PATH")
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{dest.name}.partial-", dir=dest.parent))
    try:
        subprocess.run([git, "clone", "--depth", "1", ICT_REPOSITORY, str(tmp / "repo")], check=True)
        _facekit_dir(tmp / "repo")
        os.replace(tmp / "repo", dest)
    except subprocess.CalledProcessError as err:
        raise RuntimeError(f"git clone of {ICT_REPOSITORY} failed (exit {err.returncode})") from None
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return dest
