"""Settings of the 4D association stage (the ``[association]`` table of a TOML config).

Every field is documented with its unit; configs/association.toml lists the defaults.
Defaults follow the public 4D Association release's Shelf settings where one exists.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields

from appliance.errors import ConfigError


@dataclass
class AssociationConfig:
    """Parameters of graph construction, bundle solving, triangulation and tracking."""

    # -- graph edges ------------------------------------------------------------------
    #: PAF scores are raised to this power before use (the C++ reader uses 0.2).
    paf_power: float = 0.2
    #: Raw PAF score at or below which a limb candidate (parsing edge) is dropped.
    min_paf: float = 0.0
    #: A limb candidate is kept only if it is among the best ``max_limb_partners`` PAF
    #: partners of one of its two joint candidates; 0 keeps all.
    max_limb_partners: int = 2
    #: Cross-view edge: ray-to-ray distance (metres) at which the edge weight reaches 0
    #: (weight = 1 - d / max_epi_dist; no edge beyond).
    max_epi_dist: float = 0.15
    #: Temporal edge: previous-3D-joint-to-ray distance (metres) at which the weight reaches 0.
    max_temp_dist: float = 0.2
    # -- bundle (clique) score: weighted mean of the terms below -----------------------
    w_epi: float = 2.0
    w_temp: float = 2.0
    w_paf: float = 1.0
    w_view: float = 2.0
    w_hier: float = 0.5
    #: View-count term = 1 - exp(-0.5 (k / view_count_welsch)^2) for a bundle seen in k views.
    view_count_welsch: float = 1.5
    #: 1: propose only maximal bundles (sub-bundles come back when a view conflicts; much
    #: faster); 0: propose every sub-bundle as well, as the public C++ release does.
    maximal_bundles: int = 1
    #: With maximal bundles: one limb pair's enumeration (per track, and untracked) that finds
    #: more than this many bundles is replaced by a greedy cover (at most one bundle per limb
    #: candidate), so that crowded frames stay bounded; 0: no cap.
    max_bundles: int = 256
    #: With maximal bundles: a limb candidate whose temporal weight to some track reaches this
    #: (both joints; 0.5 = rays within max_temp_dist / 2 of the track's joints) is left to
    #: the tracks' bundles and kept out of the untracked enumeration; 0: every candidate.
    track_claim: float = 0.5
    # -- assignment --------------------------------------------------------------------
    #: A bundle touching no assigned node joins an existing person only with at least this
    #: many consistent parsing / cross-view edges to that person (else a new person starts).
    min_check_count: int = 1
    #: A new (untracked) person needs at least this many assigned 2D nodes to survive.
    min_assign_count: int = 5
    #: Two tracked persons may merge (when all their edges agree) if one track is a
    #: fragment with at most this many valid joints; -1: tracked persons never merge.
    fragment_max_joints: int = 12
    # -- triangulation -------------------------------------------------------------------
    #: A joint is triangulated from at least this many views (>= 2).
    min_views: int = 2
    #: Views whose ray passes farther than this (metres) from the triangulated joint are
    #: dropped one by one (worst first) while at least ``min_views`` remain.
    triangulate_thresh: float = 0.08
    #: A tracked person's joint seen in one view only is placed on its ray at the track's
    #: bone length from its (triangulated) parent; its confidence is the detection score
    #: times this factor. 0 disables.
    single_view_confidence: float = 0.5
    #: A joint triangulated from two views only whose bone to its parent differs from the
    #: track's bone length by more than this fraction is re-placed the same way.
    bone_tolerance: float = 0.4
    #: Bones of tracked persons are limited to (1 +- bone_clamp) x the track's running bone
    #: length (the child joint moves along the bone); 0 disables.
    bone_clamp: float = 0.05
    #: Over a track's first this many frames, a running bone length that the median of its
    #: bones triangulated so far (in >= 3 views, before the clamp) contradicts by more than
    #: ``bone_birth_tolerance`` is set to that median, so a bad first frame does not lock in
    #: through the clamp; otherwise (and later) the slowly adapting mean of the clamped bones.
    #: 0: off.
    bone_birth_frames: int = 15
    bone_birth_tolerance: float = 0.2
    #: 1: the arms and legs of tracked persons get fixed bone lengths, template proportions
    #: scaled to the person (appliance.association.limb_fit); 0 disables.
    limb_fit: int = 1
    #: Coordinate-descent steps per limb chain of the limb fit.
    limb_fit_sweeps: int = 10
    # -- feedback (appliance.feedback) ---------------------------------------------------
    #: 1: the previous frame's tracks are rendered into every view (capsule proxy, z-buffer)
    #: and their soft occupancy reweights the temporal edges (paper Eqn. 4); 0: off unless
    #: ``Associator.step`` is given masks.
    feedback: int = 0
    #: Mask size / image size of the rendered feedback masks.
    feedback_scale: float = 0.125
    #: Occupancy falls from 1 at a mask's edge to 0 this many (full-resolution) pixels outside.
    feedback_falloff_px: float = 40.0
    # -- tracking -------------------------------------------------------------------------
    #: A new track needs at least this many triangulated joints in its first frame.
    birth_min_joints: int = 6
    #: A track is reported only after it has been seen in this many frames.
    birth_frames: int = 2
    #: A track unseen for more than this many frames dies.
    death_frames: int = 5
    #: A joint not triangulated this frame is carried from its last estimate (moved with
    #: the person) for at most this many frames, with confidence multiplied by
    #: ``hold_confidence`` per frame; 0 disables.
    hold_frames: int = 10
    hold_confidence: float = 0.7
    # -- identity across absences (appliance.association.reid) ----------------------------
    #: A reported track that dies is kept this many frames since it was last seen (150 = 5 s
    #: at 30 fps: 3 s away from the volume plus walking out of and back into the views); a
    #: newcomer matching it gets its id back; 0 disables.
    reid_frames: int = 150
    #: Newcomer and absent track match only if the median relative difference of their bone
    #: lengths (|l_new - l_absent| / l_absent) is at most this.
    reid_bone_tolerance: float = 0.2
    #: ... over at least this many bones both have.
    reid_min_bones: int = 2
    #: ... and only if the newcomer is within this floor distance (metres) of where the track
    #: was last seen, plus ``reid_speed_m_per_frame`` per frame of absence.
    reid_distance_m: float = 1.0
    reid_speed_m_per_frame: float = 0.06

    @classmethod
    def from_dict(cls, d: dict | None) -> "AssociationConfig":
        """Build from the ``[association]`` table; unknown keys or bad types -> ConfigError."""
        if d is None:
            return cls()
        if not isinstance(d, dict):
            raise ConfigError(f"[association] must be a table, got {type(d).__name__}")
        known = {f.name: f for f in fields(cls)}
        unknown = sorted(set(d) - set(known))
        if unknown:
            raise ConfigError(f"[association]: unknown key(s) {', '.join(unknown)}")
        values = {}
        for key, value in d.items():
            ftype = known[key].type
            want = int if ftype in (int, "int") else float
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ConfigError(f"[association] {key}: expected a number, got {value!r}")
            if want is int and not float(value).is_integer():
                raise ConfigError(f"[association] {key}: expected an integer, got {value!r}")
            values[key] = want(value)
        cfg = cls(**values)
        cfg.validate()
        return cfg

    def validate(self) -> None:
        """Raise ConfigError on out-of-range values."""
        positive = ("paf_power", "max_epi_dist", "max_temp_dist", "view_count_welsch", "triangulate_thresh",
                    "feedback_scale", "feedback_falloff_px", "reid_bone_tolerance", "reid_distance_m")
        for key in positive:
            if getattr(self, key) <= 0:
                raise ConfigError(f"[association] {key} must be > 0, got {getattr(self, key)}")
        weights = ("w_epi", "w_temp", "w_paf", "w_view", "w_hier")
        if any(getattr(self, k) < 0 for k in weights) or sum(getattr(self, k) for k in weights) <= 0:
            raise ConfigError("[association] weights w_* must be >= 0 and not all 0")
        if self.min_views < 2:
            raise ConfigError(f"[association] min_views must be >= 2, got {self.min_views}")
        if self.fragment_max_joints < -1:
            raise ConfigError(f"[association] fragment_max_joints must be >= -1, got {self.fragment_max_joints}")
        for key in ("max_limb_partners", "min_check_count", "min_assign_count", "birth_min_joints", "birth_frames",
                    "death_frames", "hold_frames", "limb_fit", "limb_fit_sweeps", "feedback", "max_bundles",
                    "reid_frames", "reid_min_bones", "reid_speed_m_per_frame", "bone_birth_frames"):
            if getattr(self, key) < 0:
                raise ConfigError(f"[association] {key} must be >= 0, got {getattr(self, key)}")
        if not 0.0 <= self.single_view_confidence <= 1.0:
            raise ConfigError(f"[association] single_view_confidence must be in [0, 1], got {self.single_view_confidence}")
        if not 0.0 <= self.track_claim <= 1.0:
            raise ConfigError(f"[association] track_claim must be in [0, 1], got {self.track_claim}")
        if self.bone_birth_tolerance < 0:
            raise ConfigError(f"[association] bone_birth_tolerance must be >= 0, got {self.bone_birth_tolerance}")
        if not 0.0 <= self.hold_confidence <= 1.0:
            raise ConfigError(f"[association] hold_confidence must be in [0, 1], got {self.hold_confidence}")

    def to_dict(self) -> dict:
        return asdict(self)
