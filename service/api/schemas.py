"""Request and response bodies of API v1 (the OpenAPI schema is generated from these)."""

from __future__ import annotations

from typing import Annotated, Any

from pydantic import BaseModel, ConfigDict, Field

from service.core.card import WINDOW_POSES
from service.core.frames import Frame, Layout, Output, PoseFormat, Units, Up

MAX_HORIZON = 100  # frames a request may ask for; the model decides what it serves

Point = Annotated[list[float], Field(min_length=3, max_length=3, description="x, y, z")]
Pose = Annotated[list[Point], Field(min_length=1, max_length=64, description="[joints][3]")]
Window = Annotated[list[Pose], Field(min_length=WINDOW_POSES, max_length=WINDOW_POSES,
                                     description=f"exactly {WINDOW_POSES} poses, oldest first")]


class PoseOptions(BaseModel):
    model_config = ConfigDict(extra="forbid")

    units: Units = Field("mm", description="units of the positions sent and returned (angle models: radians "
                                           "in and out; units apply to the positions of output 'positions'/'both')")
    layout: Layout = Field(
        "model", description="'model': the model's joints in its order; 'h36m32'/'cmu38': a position model's full "
                             "tree; 'h36m17': the 17 keypoints of 3D pose estimators (the toes and hands the "
                             "model also sees are filled in); 'h36m_expmap'/'cmu_expmap': an angle model's whole "
                             "exp-map row as triplets; /v1/models lists each model's layouts and their joints")
    frame: Frame = Field(
        "model", description="'world': global position and heading present (position models; layouts h36m32, "
                             "cmu38, h36m17)")
    output: Output = Field(
        "native", description="angle models: 'native' exp-maps, 'positions' joint positions by forward kinematics "
                              "(full tree, root-relative) instead, 'both' exp-maps and positions")
    up: Up = Field("y", description="frame 'world': the vertical axis of poses and answers, 'y' or 'z' (ROS REP "
                                    "103: right-handed, x forward, z up); heading is removed about it")

    @property
    def pose_format(self) -> PoseFormat:
        return PoseFormat(units=self.units, layout=self.layout, frame=self.frame, output=self.output, up=self.up)


class ModelSelection(PoseOptions):
    horizon: int | None = Field(None, ge=1, le=MAX_HORIZON, description="future frames (10 = 400 ms, 25 = 1 s)")
    model: str | None = Field(None, max_length=100, description="model name; default: the one for the horizon")
    uncertainty: float | None = Field(
        None, gt=0, lt=1, description="coverage of the radii to return with the frames, e.g. 0.9: each joint lies "
                                      "within its radius with this probability (within the model's calibrated "
                                      "levels, /v1/models)")


class AdaptOption(BaseModel):
    adapt: bool = Field(True, description="with an uncertainty: correct the radii online from this stream's own "
                                          "scored predictions (false: the static calibrated radii)")


class PredictRequest(ModelSelection):
    poses: Window = Field(..., description=f"the latest {WINDOW_POSES} poses, oldest first, [frames][joints][3]")


class BatchWindow(BaseModel):
    model_config = ConfigDict(extra="forbid")
    poses: Window


class PredictBatchRequest(ModelSelection):
    windows: list[BatchWindow] = Field(..., min_length=1)


class _PredictionMeta(BaseModel):
    model: str
    horizon: int
    fps: int
    units: str = Field(..., description="units of frames: 'rad' for an angle model's exp-maps, else the request's; "
                                        "positions of output 'both' are in the request's units")
    latency_ms: float


class Prediction(_PredictionMeta):
    frames: list[Pose] = Field(..., description="[horizon][joints][3], the predicted future")
    positions: list[Pose] | None = Field(None, description="[horizon][full_tree_joints][3]: an angle model's "
                                                           "positions, with output 'both'")
    radius: list[list[float]] | None = Field(None, description="[horizon][joints], in the request's units: how far "
                                                               "each joint may be off, at the coverage asked")
    observed_coverage: list[float | None] | None = Field(
        None, description="sessions with an uncertainty: per future frame, the fraction of joints inside their "
                          "radius over this session's scored predictions so far (null: none scored yet)")
    scored: list[int] | None = Field(None, description="sessions with an uncertainty: per future frame, how many "
                                                       "predictions have been scored")


class PredictionBatch(_PredictionMeta):
    predictions: list[list[Pose]]
    positions: list[list[Pose]] | None = Field(None, description="one [horizon][full_tree_joints][3] per window, "
                                                                 "with output 'both'")
    radii: list[list[list[float]]] | None = Field(None, description="one [horizon][joints] per window, in the "
                                                                    "order of predictions, when asked")


class SessionCreate(ModelSelection, AdaptOption):
    pass


class SessionCreated(BaseModel):
    session_id: str
    ttl_s: float
    model: str
    horizon: int


class SessionPoses(BaseModel):
    model_config = ConfigDict(extra="forbid")
    poses: list[Pose] = Field(..., min_length=1, max_length=250, description="1..n new poses, oldest first")


class SessionAppended(BaseModel):
    buffered: int
    prediction: Prediction | None


class SessionInfo(BaseModel):
    session_id: str
    model: str
    horizon: int
    buffered: int
    received: int
    ttl_s: float
    units: str
    layout: str
    frame: str
    output: str
    up: str
    uncertainty: float | None = None
    adapt: bool = True


class ModelInfo(BaseModel):
    name: str
    skeleton: dict
    input_frames: int
    horizons: list[int]
    fps: int
    units: str
    representation: str = Field(..., description="'positions' (mm) or 'expmap' (joint angles, rad)")
    mirror_average: bool = Field(False, description="the forecast averaged with the mirrored forecast of the mirrored "
                                                    "poses: more accurate, two passes a window, never a default")
    passes: int = Field(1, description="network passes a window (2 mirror-averaged, one per member of an "
                                       "ensemble, one per network of a joined forecast); defaults are one-pass "
                                       "models or a joined forecast")
    joined_from: str | None = Field(None, description="a joined forecast: the shorter-horizon network whose frames "
                                                      "open it (its first 400 ms are that network's)")
    layouts: dict[str, list[str]] = Field({}, description="the layouts poses may come in, each with its joints in "
                                                         "order ('h36m17': the 17 keypoints of 3D pose estimators)")
    frames: list[str] = Field(["model"], description="frames poses may come in ('world': position models, with a "
                                                     "layout that has the root and hips)")
    pose_frame: str = Field("model", description="the frame the network trained in: 'model' (the root's whole "
                            "rotation removed) or 'upright' (each frame's heading removed, the body's tilt kept; "
                            "world-frame requests' default)")
    world_root_path: str | None = Field(None, description="the root-path model that predicts where a world-frame "
                                        "answer's root goes and how it turns (None: constant velocity)")
    dataset: str
    preset: str
    accuracy: dict | None = Field(None, description="validation MPJPE (mm) from the model card; "
                                 "held_out false: the model trained on that subject too (in-sample)")
    untrained_actions: list[str] = Field([], description="the dataset's actions its training data has no file of: "
                                         "motion it never saw (CMU: washwindow), its accuracy there unlike the rest")
    uncertainty_levels: list[float] = Field([], description="calibrated coverages; any between the first and the "
                                                            "last may be asked ([]: not calibrated)")


class ModelList(BaseModel):
    models: list[ModelInfo]
    default_by_horizon: dict[str, str]
    world_default_by_horizon: dict[str, str] = Field({}, description="the default for world-frame requests")


class Health(BaseModel):
    status: str
    detail: str | None = None


class ErrorDetail(BaseModel):
    code: str = Field(..., description="machine-readable, e.g. invalid_poses, unknown_session, overloaded")
    message: str
    details: Any = None


class ErrorBody(BaseModel):
    error: ErrorDetail
