"""Expression vocabularies and protocols of the synthetic presets, shaped like the seed datasets.

Every expression is a dict of ICT (ARKit) shape weights at full strength; ``"browInnerUp"`` without
a side means both ``_L`` and ``_R``. ``jawOpen`` is not a blendshape here but the jaw articulation
(a rotation; see ``facefactor.data.synth``). The lists approximate their datasets' expressions with
the 53 ICT shapes; where a dataset's expression has no ICT counterpart the closest combination is
used and named in a comment.

Presets (default sizes are the seed datasets'):

- ``fw`` (FaceWarehouse, Cao et al. 2014): 150 identities x 47 expressions; expression 0 neutral,
  46 single action units and combinations. Split: 140 training / 10 test identities (Jiang §4.3).
- ``bu`` (BU-3DFE, Yin et al. 2006): 100 identities x (neutral + 6 prototypic emotions x 4
  intensities), emotions from their EMFACS action-unit prototypes; intensity k scales the
  prototype by k/4. Split: the first 10 identities test (Gu §3.2.1).
- ``coma`` (CoMA, Ranjan et al. 2018): 12 identities x 12 expression sequences with CoMA's names,
  each rising from neutral to its peak and back, with per-identity timing. Splits: interpolation
  (in each sequence every 10th frame to test) and leave-one-expression-out extrapolation.
- ``scape`` (FaceScape, Yang et al. 2020): 847 identities x FaceScape's 20 expressions; split:
  30% of identities test (Gu §3.2.1).
"""

from __future__ import annotations

from dataclasses import dataclass, field

__all__ = ["ExpressionDef", "Preset", "PRESETS", "expand_weights", "get_preset"]


@dataclass(frozen=True)
class ExpressionDef:
    name: str
    weights: dict[str, float]
    intensity: float = 1.0


@dataclass(frozen=True)
class Preset:
    name: str
    default_ids: int
    expressions: tuple[ExpressionDef, ...]
    #: "fixed": one sample per (identity, expression); "sequence": frames per expression.
    kind: str = "fixed"
    default_frames: int = 1
    #: how the default split is chosen: ("last", n) test = the last n identities of a default-size
    #: dataset (scaled); ("first", n); ("fraction", f).
    test_rule: tuple[str, float] = ("last", 10)
    notes: str = ""
    extra: dict = field(default_factory=dict)


def _both(name: str, w: float = 1.0) -> dict[str, float]:
    return {f"{name}_L": w, f"{name}_R": w}


def _e(name: str, **weights: float) -> ExpressionDef:
    out: dict[str, float] = {}
    for key, value in weights.items():
        if key in _PAIRED:
            out.update(_both(key, value))
        else:
            out[key] = value
    return ExpressionDef(name, out)


_PAIRED = {"browDown", "browInnerUp", "browOuterUp", "cheekPuff", "cheekSquint", "eyeBlink", "eyeLookDown",
           "eyeLookIn", "eyeLookOut", "eyeLookUp", "eyeSquint", "eyeWide", "mouthDimple", "mouthFrown",
           "mouthLowerDown", "mouthPress", "mouthSmile", "mouthStretch", "mouthUpperUp", "noseSneer"}

NEUTRAL = ExpressionDef("neutral", {})

# FaceWarehouse's 46 expression blendshapes are FACS-based action units and a few combinations.
FW_EXPRESSIONS = (
    NEUTRAL,
    _e("mouth_open", jawOpen=1.0),
    _e("eye_blink_left", eyeBlink_L=1.0),
    _e("eye_blink_right", eyeBlink_R=1.0),
    _e("eye_squint_left", eyeSquint_L=1.0),
    _e("eye_squint_right", eyeSquint_R=1.0),
    _e("eye_wide_left", eyeWide_L=1.0),
    _e("eye_wide_right", eyeWide_R=1.0),
    _e("brow_down_left", browDown_L=1.0),
    _e("brow_down_right", browDown_R=1.0),
    _e("brow_inner_up", browInnerUp=1.0),
    _e("brow_outer_up_left", browOuterUp_L=1.0),
    _e("brow_outer_up_right", browOuterUp_R=1.0),
    _e("smile_left", mouthSmile_L=1.0),
    _e("smile_right", mouthSmile_R=1.0),
    _e("smile", mouthSmile=1.0),
    _e("frown_left", mouthFrown_L=1.0),
    _e("frown_right", mouthFrown_R=1.0),
    _e("kiss", mouthPucker=1.0),
    _e("lip_funnel", mouthFunnel=1.0),
    _e("mouth_left", mouthLeft=1.0),
    _e("mouth_right", mouthRight=1.0),
    _e("jaw_left", jawLeft=1.0),
    _e("jaw_right", jawRight=1.0),
    _e("jaw_forward", jawForward=1.0),
    _e("lip_roll_lower", mouthRollLower=1.0),
    _e("lip_roll_upper", mouthRollUpper=1.0),
    _e("chin_raise", mouthShrugLower=1.0),
    _e("upper_lip_shrug", mouthShrugUpper=1.0),
    _e("lip_press", mouthPress=1.0),
    _e("mouth_stretch_left", mouthStretch_L=1.0),
    _e("mouth_stretch_right", mouthStretch_R=1.0),
    _e("dimple_left", mouthDimple_L=1.0),
    _e("dimple_right", mouthDimple_R=1.0),
    _e("upper_lip_up", mouthUpperUp=1.0),
    _e("lower_lip_down", mouthLowerDown=1.0),
    _e("cheek_puff", cheekPuff=1.0),
    _e("cheek_squint_left", cheekSquint_L=1.0),
    _e("cheek_squint_right", cheekSquint_R=1.0),
    _e("sneer", noseSneer=1.0),
    _e("open_smile", jawOpen=0.5, mouthSmile=1.0),
    _e("mouth_wide_open", jawOpen=1.0, mouthStretch=0.6),
    _e("surprise", browInnerUp=1.0, browOuterUp=1.0, eyeWide=0.8, jawOpen=0.4),
    _e("anger", browDown=1.0, eyeSquint=0.6, mouthPress=0.8),
    _e("sadness", browInnerUp=0.8, mouthFrown=1.0, mouthShrugLower=0.4),
    _e("disgust", noseSneer=1.0, mouthUpperUp=0.8, browDown=0.4),
    _e("open_funnel", jawOpen=0.35, mouthFunnel=1.0),
)

# BU-3DFE: EMFACS prototypes. AU23 (lip tightener) has no ICT shape: mouthPress stands in.
_BU_PROTOTYPES = {
    "AN": dict(browDown=1.0, eyeWide=0.4, eyeSquint=0.6, mouthPress=1.0),           # AU4+5+7+23/24
    "DI": dict(noseSneer=1.0, mouthFrown=0.8, mouthLowerDown=0.6, mouthUpperUp=0.6),  # AU9+15+16(+10)
    "FE": dict(browInnerUp=1.0, browOuterUp=0.8, browDown=0.4, eyeWide=1.0, eyeSquint=0.3,
               mouthStretch=0.8, jawOpen=0.35),                                      # AU1+2+4+5+7+20+26
    "HA": dict(cheekSquint=0.8, mouthSmile=1.0, jawOpen=0.15),                       # AU6+12(+25)
    "SA": dict(browInnerUp=1.0, browDown=0.3, mouthFrown=1.0),                       # AU1+4+15
    "SU": dict(browInnerUp=1.0, browOuterUp=1.0, eyeWide=0.9, jawOpen=0.6),          # AU1+2+5+26
}
BU_EMOTIONS = tuple(_BU_PROTOTYPES)


def _bu_expressions() -> tuple[ExpressionDef, ...]:
    out = [ExpressionDef("NE", {}, 0.0)]
    for code, proto in _BU_PROTOTYPES.items():
        base = _e(code, **proto)
        for level in (1, 2, 3, 4):
            out.append(ExpressionDef(code, {k: v * level / 4 for k, v in base.weights.items()}, float(level)))
    return tuple(out)


# CoMA's 12 sequences; where CoMA's motion has no ICT shape the closest combination stands in.
COMA_EXPRESSIONS = (
    _e("bareteeth", mouthUpperUp=1.0, mouthLowerDown=1.0, mouthStretch=0.5),
    _e("cheeks_in", cheekPuff=-0.6, mouthPucker=0.4),  # cheeks sucked in: a negative puff
    _e("eyebrow", browInnerUp=1.0, browOuterUp=1.0),
    _e("high_smile", mouthSmile=1.0, cheekSquint=0.8, eyeSquint=0.4),
    _e("lips_back", mouthStretch=1.0, mouthPress=0.6),
    _e("lips_up", mouthShrugUpper=1.0, mouthUpperUp=0.7),
    _e("mouth_down", mouthFrown=1.0, mouthLowerDown=0.6),
    _e("mouth_extreme", jawOpen=1.0, mouthStretch=0.8),
    _e("mouth_middle", mouthPucker=0.6, mouthFunnel=0.5, mouthPress=0.3),
    _e("mouth_open", jawOpen=0.8),
    _e("mouth_side", mouthLeft=1.0, jawLeft=0.4),
    _e("mouth_up", mouthShrugLower=1.0, mouthShrugUpper=0.6, mouthRollLower=0.3),
)

FACESCAPE_EXPRESSIONS = (
    ExpressionDef("1_neutral", {}),
    _e("2_smile", mouthSmile=1.0, cheekSquint=0.6),
    _e("3_mouth_stretch", jawOpen=1.0, mouthStretch=0.3),
    _e("4_anger", browDown=1.0, eyeSquint=0.5, mouthPress=0.8, noseSneer=0.3),
    _e("5_jaw_left", jawLeft=1.0),
    _e("6_jaw_right", jawRight=1.0),
    _e("7_jaw_forward", jawForward=1.0),
    _e("8_mouth_left", mouthLeft=1.0),
    _e("9_mouth_right", mouthRight=1.0),
    _e("10_dimpler", mouthDimple=1.0),
    _e("11_chin_raiser", mouthShrugLower=1.0),
    _e("12_lip_puckerer", mouthPucker=1.0),
    _e("13_lip_funneler", mouthFunnel=1.0, jawOpen=0.2),
    _e("14_sadness", browInnerUp=0.9, mouthFrown=1.0),
    _e("15_lip_roll", mouthRollLower=1.0, mouthRollUpper=1.0),
    _e("16_grin", mouthSmile=1.0, mouthStretch=0.5, mouthUpperUp=0.5, jawOpen=0.2),
    _e("17_cheek_blowing", cheekPuff=1.0, mouthPress=0.3),
    _e("18_eye_closed", eyeBlink=1.0),
    _e("19_brow_raiser", browInnerUp=1.0, browOuterUp=1.0),
    _e("20_brow_lower", browDown=1.0),
)

PRESETS: dict[str, Preset] = {
    "fw": Preset("fw", 150, FW_EXPRESSIONS, test_rule=("last", 10)),
    "bu": Preset("bu", 100, _bu_expressions(), test_rule=("first", 10)),
    "coma": Preset("coma", 12, COMA_EXPRESSIONS, kind="sequence", default_frames=140, test_rule=("none", 0)),
    "scape": Preset("scape", 847, FACESCAPE_EXPRESSIONS, test_rule=("fraction", 0.3)),
}


def get_preset(name: str) -> Preset:
    try:
        return PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown preset {name!r}; choose from {', '.join(PRESETS)}") from None


def expand_weights(weights: dict[str, float], names: tuple[str, ...] | list[str]) -> "list[float]":
    """Dense weight vector over ``names`` (shape names absent from ``names`` raise)."""
    index = {n: i for i, n in enumerate(names)}
    out = [0.0] * len(names)
    for key, value in weights.items():
        if key not in index:
            raise ValueError(f"expression shape {key!r} is not in this face source")
        out[index[key]] += value
    return out
