from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class Frame(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    FRAME_ROBOT: _ClassVar[Frame]
    FRAME_ODOM: _ClassVar[Frame]

class PlannerKind(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    PLANNER_UNSPECIFIED: _ClassVar[PlannerKind]
    PLANNER_DLP: _ClassVar[PlannerKind]
    PLANNER_CEM: _ClassVar[PlannerKind]
    PLANNER_MPPI: _ClassVar[PlannerKind]

class FollowMode(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    FOLLOW_MODE_UNSPECIFIED: _ClassVar[FollowMode]
    FOLLOW_MODE_CFG: _ClassVar[FollowMode]
    FOLLOW_MODE_SAMPLING: _ClassVar[FollowMode]

class ImageFormat(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    IMAGE_FORMAT_UNSPECIFIED: _ClassVar[ImageFormat]
    IMAGE_FORMAT_JPEG: _ClassVar[ImageFormat]
    IMAGE_FORMAT_PNG: _ClassVar[ImageFormat]
    IMAGE_FORMAT_RAW: _ClassVar[ImageFormat]
FRAME_ROBOT: Frame
FRAME_ODOM: Frame
PLANNER_UNSPECIFIED: PlannerKind
PLANNER_DLP: PlannerKind
PLANNER_CEM: PlannerKind
PLANNER_MPPI: PlannerKind
FOLLOW_MODE_UNSPECIFIED: FollowMode
FOLLOW_MODE_CFG: FollowMode
FOLLOW_MODE_SAMPLING: FollowMode
IMAGE_FORMAT_UNSPECIFIED: ImageFormat
IMAGE_FORMAT_JPEG: ImageFormat
IMAGE_FORMAT_PNG: ImageFormat
IMAGE_FORMAT_RAW: ImageFormat

class FloatArray(_message.Message):
    __slots__ = ("shape", "data")
    SHAPE_FIELD_NUMBER: _ClassVar[int]
    DATA_FIELD_NUMBER: _ClassVar[int]
    shape: _containers.RepeatedScalarFieldContainer[int]
    data: bytes
    def __init__(self, shape: _Optional[_Iterable[int]] = ..., data: _Optional[bytes] = ...) -> None: ...

class RawImage(_message.Message):
    __slots__ = ("height", "width", "rgb")
    HEIGHT_FIELD_NUMBER: _ClassVar[int]
    WIDTH_FIELD_NUMBER: _ClassVar[int]
    RGB_FIELD_NUMBER: _ClassVar[int]
    height: int
    width: int
    rgb: bytes
    def __init__(self, height: _Optional[int] = ..., width: _Optional[int] = ..., rgb: _Optional[bytes] = ...) -> None: ...

class Image(_message.Message):
    __slots__ = ("encoded", "raw")
    ENCODED_FIELD_NUMBER: _ClassVar[int]
    RAW_FIELD_NUMBER: _ClassVar[int]
    encoded: bytes
    raw: RawImage
    def __init__(self, encoded: _Optional[bytes] = ..., raw: _Optional[_Union[RawImage, _Mapping]] = ...) -> None: ...

class Pose2D(_message.Message):
    __slots__ = ("x", "y", "yaw")
    X_FIELD_NUMBER: _ClassVar[int]
    Y_FIELD_NUMBER: _ClassVar[int]
    YAW_FIELD_NUMBER: _ClassVar[int]
    x: float
    y: float
    yaw: float
    def __init__(self, x: _Optional[float] = ..., y: _Optional[float] = ..., yaw: _Optional[float] = ...) -> None: ...

class Point2D(_message.Message):
    __slots__ = ("x", "y")
    X_FIELD_NUMBER: _ClassVar[int]
    Y_FIELD_NUMBER: _ClassVar[int]
    x: float
    y: float
    def __init__(self, x: _Optional[float] = ..., y: _Optional[float] = ...) -> None: ...

class Velocity(_message.Message):
    __slots__ = ("v", "w")
    V_FIELD_NUMBER: _ClassVar[int]
    W_FIELD_NUMBER: _ClassVar[int]
    v: float
    w: float
    def __init__(self, v: _Optional[float] = ..., w: _Optional[float] = ...) -> None: ...

class Observation(_message.Message):
    __slots__ = ("stamp", "image", "pose", "last_action")
    STAMP_FIELD_NUMBER: _ClassVar[int]
    IMAGE_FIELD_NUMBER: _ClassVar[int]
    POSE_FIELD_NUMBER: _ClassVar[int]
    LAST_ACTION_FIELD_NUMBER: _ClassVar[int]
    stamp: float
    image: Image
    pose: Pose2D
    last_action: Velocity
    def __init__(self, stamp: _Optional[float] = ..., image: _Optional[_Union[Image, _Mapping]] = ..., pose: _Optional[_Union[Pose2D, _Mapping]] = ..., last_action: _Optional[_Union[Velocity, _Mapping]] = ...) -> None: ...

class Goal(_message.Message):
    __slots__ = ("pose", "frame", "image", "visible")
    POSE_FIELD_NUMBER: _ClassVar[int]
    FRAME_FIELD_NUMBER: _ClassVar[int]
    IMAGE_FIELD_NUMBER: _ClassVar[int]
    VISIBLE_FIELD_NUMBER: _ClassVar[int]
    pose: Pose2D
    frame: Frame
    image: Image
    visible: bool
    def __init__(self, pose: _Optional[_Union[Pose2D, _Mapping]] = ..., frame: _Optional[_Union[Frame, str]] = ..., image: _Optional[_Union[Image, _Mapping]] = ..., visible: _Optional[bool] = ...) -> None: ...

class CostWeights(_message.Message):
    __slots__ = ("img", "prior", "ent", "vq", "gamma", "raw_units")
    IMG_FIELD_NUMBER: _ClassVar[int]
    PRIOR_FIELD_NUMBER: _ClassVar[int]
    ENT_FIELD_NUMBER: _ClassVar[int]
    VQ_FIELD_NUMBER: _ClassVar[int]
    GAMMA_FIELD_NUMBER: _ClassVar[int]
    RAW_UNITS_FIELD_NUMBER: _ClassVar[int]
    img: float
    prior: float
    ent: float
    vq: float
    gamma: float
    raw_units: bool
    def __init__(self, img: _Optional[float] = ..., prior: _Optional[float] = ..., ent: _Optional[float] = ..., vq: _Optional[float] = ..., gamma: _Optional[float] = ..., raw_units: _Optional[bool] = ...) -> None: ...

class CodeConstraints(_message.Message):
    __slots__ = ("max_speed", "no_left_turns", "no_right_turns")
    MAX_SPEED_FIELD_NUMBER: _ClassVar[int]
    NO_LEFT_TURNS_FIELD_NUMBER: _ClassVar[int]
    NO_RIGHT_TURNS_FIELD_NUMBER: _ClassVar[int]
    max_speed: float
    no_left_turns: bool
    no_right_turns: bool
    def __init__(self, max_speed: _Optional[float] = ..., no_left_turns: _Optional[bool] = ..., no_right_turns: _Optional[bool] = ...) -> None: ...

class PlanOptions(_message.Message):
    __slots__ = ("planner", "iterations", "candidates", "horizon", "weights", "constraints", "budget_ms", "seed", "omit_candidates")
    PLANNER_FIELD_NUMBER: _ClassVar[int]
    ITERATIONS_FIELD_NUMBER: _ClassVar[int]
    CANDIDATES_FIELD_NUMBER: _ClassVar[int]
    HORIZON_FIELD_NUMBER: _ClassVar[int]
    WEIGHTS_FIELD_NUMBER: _ClassVar[int]
    CONSTRAINTS_FIELD_NUMBER: _ClassVar[int]
    BUDGET_MS_FIELD_NUMBER: _ClassVar[int]
    SEED_FIELD_NUMBER: _ClassVar[int]
    OMIT_CANDIDATES_FIELD_NUMBER: _ClassVar[int]
    planner: PlannerKind
    iterations: int
    candidates: int
    horizon: int
    weights: CostWeights
    constraints: CodeConstraints
    budget_ms: float
    seed: int
    omit_candidates: bool
    def __init__(self, planner: _Optional[_Union[PlannerKind, str]] = ..., iterations: _Optional[int] = ..., candidates: _Optional[int] = ..., horizon: _Optional[int] = ..., weights: _Optional[_Union[CostWeights, _Mapping]] = ..., constraints: _Optional[_Union[CodeConstraints, _Mapping]] = ..., budget_ms: _Optional[float] = ..., seed: _Optional[int] = ..., omit_candidates: _Optional[bool] = ...) -> None: ...

class PlanRequest(_message.Message):
    __slots__ = ("history", "goal", "options", "robot_id")
    HISTORY_FIELD_NUMBER: _ClassVar[int]
    GOAL_FIELD_NUMBER: _ClassVar[int]
    OPTIONS_FIELD_NUMBER: _ClassVar[int]
    ROBOT_ID_FIELD_NUMBER: _ClassVar[int]
    history: _containers.RepeatedCompositeFieldContainer[Observation]
    goal: Goal
    options: PlanOptions
    robot_id: str
    def __init__(self, history: _Optional[_Iterable[_Union[Observation, _Mapping]]] = ..., goal: _Optional[_Union[Goal, _Mapping]] = ..., options: _Optional[_Union[PlanOptions, _Mapping]] = ..., robot_id: _Optional[str] = ...) -> None: ...

class FollowPathRequest(_message.Message):
    __slots__ = ("history", "path", "subgoal", "frame", "mode", "omega", "options", "robot_id")
    HISTORY_FIELD_NUMBER: _ClassVar[int]
    PATH_FIELD_NUMBER: _ClassVar[int]
    SUBGOAL_FIELD_NUMBER: _ClassVar[int]
    FRAME_FIELD_NUMBER: _ClassVar[int]
    MODE_FIELD_NUMBER: _ClassVar[int]
    OMEGA_FIELD_NUMBER: _ClassVar[int]
    OPTIONS_FIELD_NUMBER: _ClassVar[int]
    ROBOT_ID_FIELD_NUMBER: _ClassVar[int]
    history: _containers.RepeatedCompositeFieldContainer[Observation]
    path: _containers.RepeatedCompositeFieldContainer[Point2D]
    subgoal: Point2D
    frame: Frame
    mode: FollowMode
    omega: float
    options: PlanOptions
    robot_id: str
    def __init__(self, history: _Optional[_Iterable[_Union[Observation, _Mapping]]] = ..., path: _Optional[_Iterable[_Union[Point2D, _Mapping]]] = ..., subgoal: _Optional[_Union[Point2D, _Mapping]] = ..., frame: _Optional[_Union[Frame, str]] = ..., mode: _Optional[_Union[FollowMode, str]] = ..., omega: _Optional[float] = ..., options: _Optional[_Union[PlanOptions, _Mapping]] = ..., robot_id: _Optional[str] = ...) -> None: ...

class ImagineRequest(_message.Message):
    __slots__ = ("history", "actions", "steps", "nfe", "format", "seed")
    HISTORY_FIELD_NUMBER: _ClassVar[int]
    ACTIONS_FIELD_NUMBER: _ClassVar[int]
    STEPS_FIELD_NUMBER: _ClassVar[int]
    NFE_FIELD_NUMBER: _ClassVar[int]
    FORMAT_FIELD_NUMBER: _ClassVar[int]
    SEED_FIELD_NUMBER: _ClassVar[int]
    history: _containers.RepeatedCompositeFieldContainer[Observation]
    actions: _containers.RepeatedCompositeFieldContainer[Velocity]
    steps: int
    nfe: int
    format: ImageFormat
    seed: int
    def __init__(self, history: _Optional[_Iterable[_Union[Observation, _Mapping]]] = ..., actions: _Optional[_Iterable[_Union[Velocity, _Mapping]]] = ..., steps: _Optional[int] = ..., nfe: _Optional[int] = ..., format: _Optional[_Union[ImageFormat, str]] = ..., seed: _Optional[int] = ...) -> None: ...

class ImaginedFrame(_message.Message):
    __slots__ = ("step", "stamp", "image", "pose", "c_vq", "c_ent")
    STEP_FIELD_NUMBER: _ClassVar[int]
    STAMP_FIELD_NUMBER: _ClassVar[int]
    IMAGE_FIELD_NUMBER: _ClassVar[int]
    POSE_FIELD_NUMBER: _ClassVar[int]
    C_VQ_FIELD_NUMBER: _ClassVar[int]
    C_ENT_FIELD_NUMBER: _ClassVar[int]
    step: int
    stamp: float
    image: Image
    pose: Pose2D
    c_vq: float
    c_ent: float
    def __init__(self, step: _Optional[int] = ..., stamp: _Optional[float] = ..., image: _Optional[_Union[Image, _Mapping]] = ..., pose: _Optional[_Union[Pose2D, _Mapping]] = ..., c_vq: _Optional[float] = ..., c_ent: _Optional[float] = ...) -> None: ...

class DriveRequest(_message.Message):
    __slots__ = ("observation", "goal", "path", "config")
    OBSERVATION_FIELD_NUMBER: _ClassVar[int]
    GOAL_FIELD_NUMBER: _ClassVar[int]
    PATH_FIELD_NUMBER: _ClassVar[int]
    CONFIG_FIELD_NUMBER: _ClassVar[int]
    observation: Observation
    goal: Goal
    path: PathUpdate
    config: DriveConfig
    def __init__(self, observation: _Optional[_Union[Observation, _Mapping]] = ..., goal: _Optional[_Union[Goal, _Mapping]] = ..., path: _Optional[_Union[PathUpdate, _Mapping]] = ..., config: _Optional[_Union[DriveConfig, _Mapping]] = ...) -> None: ...

class PathUpdate(_message.Message):
    __slots__ = ("path", "frame", "mode", "omega")
    PATH_FIELD_NUMBER: _ClassVar[int]
    FRAME_FIELD_NUMBER: _ClassVar[int]
    MODE_FIELD_NUMBER: _ClassVar[int]
    OMEGA_FIELD_NUMBER: _ClassVar[int]
    path: _containers.RepeatedCompositeFieldContainer[Point2D]
    frame: Frame
    mode: FollowMode
    omega: float
    def __init__(self, path: _Optional[_Iterable[_Union[Point2D, _Mapping]]] = ..., frame: _Optional[_Union[Frame, str]] = ..., mode: _Optional[_Union[FollowMode, str]] = ..., omega: _Optional[float] = ...) -> None: ...

class DriveConfig(_message.Message):
    __slots__ = ("options", "robot_id")
    OPTIONS_FIELD_NUMBER: _ClassVar[int]
    ROBOT_ID_FIELD_NUMBER: _ClassVar[int]
    options: PlanOptions
    robot_id: str
    def __init__(self, options: _Optional[_Union[PlanOptions, _Mapping]] = ..., robot_id: _Optional[str] = ...) -> None: ...

class DriveResponse(_message.Message):
    __slots__ = ("plan", "observations_received", "observations_dropped")
    PLAN_FIELD_NUMBER: _ClassVar[int]
    OBSERVATIONS_RECEIVED_FIELD_NUMBER: _ClassVar[int]
    OBSERVATIONS_DROPPED_FIELD_NUMBER: _ClassVar[int]
    plan: PlanResponse
    observations_received: int
    observations_dropped: int
    def __init__(self, plan: _Optional[_Union[PlanResponse, _Mapping]] = ..., observations_received: _Optional[int] = ..., observations_dropped: _Optional[int] = ...) -> None: ...

class Timing(_message.Message):
    __slots__ = ("queue_ms", "image_decode_ms", "vae_ms", "encode_ms", "search_ms", "decode_ms", "total_ms", "model_ms")
    QUEUE_MS_FIELD_NUMBER: _ClassVar[int]
    IMAGE_DECODE_MS_FIELD_NUMBER: _ClassVar[int]
    VAE_MS_FIELD_NUMBER: _ClassVar[int]
    ENCODE_MS_FIELD_NUMBER: _ClassVar[int]
    SEARCH_MS_FIELD_NUMBER: _ClassVar[int]
    DECODE_MS_FIELD_NUMBER: _ClassVar[int]
    TOTAL_MS_FIELD_NUMBER: _ClassVar[int]
    MODEL_MS_FIELD_NUMBER: _ClassVar[int]
    queue_ms: float
    image_decode_ms: float
    vae_ms: float
    encode_ms: float
    search_ms: float
    decode_ms: float
    total_ms: float
    model_ms: float
    def __init__(self, queue_ms: _Optional[float] = ..., image_decode_ms: _Optional[float] = ..., vae_ms: _Optional[float] = ..., encode_ms: _Optional[float] = ..., search_ms: _Optional[float] = ..., decode_ms: _Optional[float] = ..., total_ms: _Optional[float] = ..., model_ms: _Optional[float] = ...) -> None: ...

class PlanResponse(_message.Message):
    __slots__ = ("actions", "poses", "dt", "observation_stamp", "valid_until", "cost_terms", "candidate_poses", "candidate_costs", "iterations_done", "iterations_requested", "timing", "planner", "request_id", "pose_codes", "action_codes")
    class CostTermsEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: float
        def __init__(self, key: _Optional[str] = ..., value: _Optional[float] = ...) -> None: ...
    ACTIONS_FIELD_NUMBER: _ClassVar[int]
    POSES_FIELD_NUMBER: _ClassVar[int]
    DT_FIELD_NUMBER: _ClassVar[int]
    OBSERVATION_STAMP_FIELD_NUMBER: _ClassVar[int]
    VALID_UNTIL_FIELD_NUMBER: _ClassVar[int]
    COST_TERMS_FIELD_NUMBER: _ClassVar[int]
    CANDIDATE_POSES_FIELD_NUMBER: _ClassVar[int]
    CANDIDATE_COSTS_FIELD_NUMBER: _ClassVar[int]
    ITERATIONS_DONE_FIELD_NUMBER: _ClassVar[int]
    ITERATIONS_REQUESTED_FIELD_NUMBER: _ClassVar[int]
    TIMING_FIELD_NUMBER: _ClassVar[int]
    PLANNER_FIELD_NUMBER: _ClassVar[int]
    REQUEST_ID_FIELD_NUMBER: _ClassVar[int]
    POSE_CODES_FIELD_NUMBER: _ClassVar[int]
    ACTION_CODES_FIELD_NUMBER: _ClassVar[int]
    actions: FloatArray
    poses: FloatArray
    dt: float
    observation_stamp: float
    valid_until: float
    cost_terms: _containers.ScalarMap[str, float]
    candidate_poses: FloatArray
    candidate_costs: FloatArray
    iterations_done: int
    iterations_requested: int
    timing: Timing
    planner: str
    request_id: str
    pose_codes: _containers.RepeatedScalarFieldContainer[int]
    action_codes: _containers.RepeatedScalarFieldContainer[int]
    def __init__(self, actions: _Optional[_Union[FloatArray, _Mapping]] = ..., poses: _Optional[_Union[FloatArray, _Mapping]] = ..., dt: _Optional[float] = ..., observation_stamp: _Optional[float] = ..., valid_until: _Optional[float] = ..., cost_terms: _Optional[_Mapping[str, float]] = ..., candidate_poses: _Optional[_Union[FloatArray, _Mapping]] = ..., candidate_costs: _Optional[_Union[FloatArray, _Mapping]] = ..., iterations_done: _Optional[int] = ..., iterations_requested: _Optional[int] = ..., timing: _Optional[_Union[Timing, _Mapping]] = ..., planner: _Optional[str] = ..., request_id: _Optional[str] = ..., pose_codes: _Optional[_Iterable[int]] = ..., action_codes: _Optional[_Iterable[int]] = ...) -> None: ...

class GetModelInfoRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class ModelInfo(_message.Message):
    __slots__ = ("preset", "trainable_parameters", "rate_hz", "dt", "context_length", "horizon", "image_size", "image_codebook_size", "pose_codebook_size", "action_codebook_size", "planners", "follow_modes", "trained", "proto_version", "device", "checkpoint_metadata")
    class CheckpointMetadataEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: str
        def __init__(self, key: _Optional[str] = ..., value: _Optional[str] = ...) -> None: ...
    PRESET_FIELD_NUMBER: _ClassVar[int]
    TRAINABLE_PARAMETERS_FIELD_NUMBER: _ClassVar[int]
    RATE_HZ_FIELD_NUMBER: _ClassVar[int]
    DT_FIELD_NUMBER: _ClassVar[int]
    CONTEXT_LENGTH_FIELD_NUMBER: _ClassVar[int]
    HORIZON_FIELD_NUMBER: _ClassVar[int]
    IMAGE_SIZE_FIELD_NUMBER: _ClassVar[int]
    IMAGE_CODEBOOK_SIZE_FIELD_NUMBER: _ClassVar[int]
    POSE_CODEBOOK_SIZE_FIELD_NUMBER: _ClassVar[int]
    ACTION_CODEBOOK_SIZE_FIELD_NUMBER: _ClassVar[int]
    PLANNERS_FIELD_NUMBER: _ClassVar[int]
    FOLLOW_MODES_FIELD_NUMBER: _ClassVar[int]
    TRAINED_FIELD_NUMBER: _ClassVar[int]
    PROTO_VERSION_FIELD_NUMBER: _ClassVar[int]
    DEVICE_FIELD_NUMBER: _ClassVar[int]
    CHECKPOINT_METADATA_FIELD_NUMBER: _ClassVar[int]
    preset: str
    trainable_parameters: int
    rate_hz: float
    dt: float
    context_length: int
    horizon: int
    image_size: int
    image_codebook_size: int
    pose_codebook_size: int
    action_codebook_size: int
    planners: _containers.RepeatedScalarFieldContainer[str]
    follow_modes: _containers.RepeatedScalarFieldContainer[str]
    trained: bool
    proto_version: str
    device: str
    checkpoint_metadata: _containers.ScalarMap[str, str]
    def __init__(self, preset: _Optional[str] = ..., trainable_parameters: _Optional[int] = ..., rate_hz: _Optional[float] = ..., dt: _Optional[float] = ..., context_length: _Optional[int] = ..., horizon: _Optional[int] = ..., image_size: _Optional[int] = ..., image_codebook_size: _Optional[int] = ..., pose_codebook_size: _Optional[int] = ..., action_codebook_size: _Optional[int] = ..., planners: _Optional[_Iterable[str]] = ..., follow_modes: _Optional[_Iterable[str]] = ..., trained: _Optional[bool] = ..., proto_version: _Optional[str] = ..., device: _Optional[str] = ..., checkpoint_metadata: _Optional[_Mapping[str, str]] = ...) -> None: ...
