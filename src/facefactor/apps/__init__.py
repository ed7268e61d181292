"""Applications of the face models, once for every model on the shared interface.

Expression transfer, neutralisation, interpolation along one factor, sampling (whole faces,
identities alone, expressions alone, with intensity or action-unit control), recognition from
identity codes and editing along principal directions of a code. Each is a library function on a
``FaceModel`` and tensors; ``facefactor.cli.apps`` wraps them as CLI commands that read faces
(mesh files or ``STORE#index``, :mod:`facefactor.apps.inputs`) and write meshes atomically.
A model that lacks what a function needs raises a plain ``CapabilityError`` (a ValueError).
"""

from facefactor.apps.controls import (
    condition_action_units,
    parse_action_units,
    scale_expression,
    supports_intensity,
)
from facefactor.apps.edit import (
    CodeStatistics,
    code_statistics,
    edit_codes,
    edit_face,
    parse_direction,
    run_code_statistics,
    source_code_statistics,
    statistics_indices,
)
from facefactor.apps.factors import ALL, CODE_FACTORS, factor_names, get_factor, require_factor, with_factor
from facefactor.apps.inputs import (
    FaceSet,
    TopologyMismatchError,
    check_topology,
    encode_faces,
    face_set,
    folder_identity,
    load_face,
    load_faces,
    parse_face_spec,
)
from facefactor.apps.interpolate import interpolate, interpolate_codes, interpolation_weights
from facefactor.apps.neutralize import neutralize
from facefactor.apps.recognize import ProbeResult, Recognition, gallery_set, probe_set, recognize
from facefactor.apps.sample import SAMPLE_FACTORS, sample_codes, sample_faces
from facefactor.apps.transfer import transfer_codes, transfer_expression
from facefactor.apps.fit import CodePrior, FitConfig, FitResult, align_scan, as_scan, code_prior, fit
from facefactor.apps.register import RegistrationResult, register_scan

__all__ = [
    "ALL",
    "CODE_FACTORS",
    "SAMPLE_FACTORS",
    "CodeStatistics",
    "FaceSet",
    "ProbeResult",
    "Recognition",
    "TopologyMismatchError",
    "check_topology",
    "code_statistics",
    "condition_action_units",
    "edit_codes",
    "edit_face",
    "encode_faces",
    "face_set",
    "factor_names",
    "folder_identity",
    "gallery_set",
    "get_factor",
    "interpolate",
    "interpolate_codes",
    "interpolation_weights",
    "load_face",
    "load_faces",
    "neutralize",
    "parse_action_units",
    "parse_direction",
    "parse_face_spec",
    "probe_set",
    "recognize",
    "require_factor",
    "run_code_statistics",
    "sample_codes",
    "sample_faces",
    "scale_expression",
    "source_code_statistics",
    "statistics_indices",
    "supports_intensity",
    "transfer_codes",
    "transfer_expression",
    "with_factor",
    # fitting raw scans, registration
    "CodePrior",
    "FitConfig",
    "FitResult",
    "RegistrationResult",
    "align_scan",
    "as_scan",
    "code_prior",
    "fit",
    "register_scan",
]
