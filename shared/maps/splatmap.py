"""The splat map: a set of 3D Gaussians as 3DGS stores them.

Storage follows the trained parameters (float32, as in a 3DGS PLY): means, raw
quaternions (w, x, y, z), log-scales and logit opacities. The activated quantities
(unit quaternions, scales, opacities, covariances) are derived on demand in float64
and cached. Keeping the parameters, not the activations, is what makes
PLY -> map -> PLY exact and what the Fisher information is taken with respect to.

`pos_var` is an optional extra isotropic position variance per splat [m^2]: the map
belief's uncertainty about where a splat is, added to the AV@R distance variance.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

SH_C0 = 0.28209479177387814  # Y_0^0; RGB = 0.5 + SH_C0 * f_dc


def _check_array(name: str, a: np.ndarray, shape_tail: tuple[int, ...], n: int | None) -> np.ndarray:
    a = np.asarray(a)
    if a.ndim != 1 + len(shape_tail) or a.shape[1:] != shape_tail:
        raise ValueError(f"{name}: expected shape [N, {', '.join(map(str, shape_tail))}]"
                         f"{'' if shape_tail else ''}, got {list(a.shape)}")
    if n is not None and a.shape[0] != n:
        raise ValueError(f"{name}: expected {n} rows (as means), got {a.shape[0]}")
    if not np.issubdtype(a.dtype, np.floating):
        raise ValueError(f"{name}: expected a float array, got dtype {a.dtype}")
    bad = ~np.isfinite(a)
    if bad.any():
        row = int(np.argwhere(bad)[0][0])
        raise ValueError(f"{name}: non-finite value at row {row}")
    return np.ascontiguousarray(a, dtype=np.float32)


@dataclass(frozen=True, eq=False)
class SplatMap:
    means: np.ndarray  # [N, 3] float32, world frame [m]
    quats: np.ndarray  # [N, 4] float32, (w, x, y, z), not necessarily unit (as trained)
    log_scales: np.ndarray  # [N, 3] float32, log of the std-dev along each principal axis
    opacity_logits: np.ndarray  # [N] float32, logit of opacity
    sh_dc: np.ndarray  # [N, 3] float32, SH degree-0 coefficients
    sh_rest: np.ndarray | None = None  # [N, 3*K] float32, channel-major (f_rest_0..), or None
    pos_var: np.ndarray | None = None  # [N] float32 extra position variance [m^2], or None
    extra: dict[str, np.ndarray] = field(default_factory=dict)  # other PLY properties, [N] each

    def __post_init__(self) -> None:
        means = _check_array("means", self.means, (3,), None)
        n = means.shape[0]
        object.__setattr__(self, "means", means)
        object.__setattr__(self, "quats", _check_array("quats", self.quats, (4,), n))
        object.__setattr__(self, "log_scales", _check_array("log_scales", self.log_scales, (3,), n))
        object.__setattr__(self, "opacity_logits", _check_array("opacity_logits", self.opacity_logits, (), n))
        object.__setattr__(self, "sh_dc", _check_array("sh_dc", self.sh_dc, (3,), n))
        if self.sh_rest is not None:
            rest = np.asarray(self.sh_rest)
            if rest.ndim != 2 or rest.shape[1] % 3 != 0:
                raise ValueError(f"sh_rest: expected shape [N, 3*K], got {list(rest.shape)}")
            object.__setattr__(self, "sh_rest", _check_array("sh_rest", rest, (rest.shape[1],), n))
        if self.pos_var is not None:
            pv = _check_array("pos_var", self.pos_var, (), n)
            if (pv < 0).any():
                raise ValueError(f"pos_var: negative variance at row {int(np.argmax(pv < 0))}")
            object.__setattr__(self, "pos_var", pv)
        q64 = self.quats.astype(np.float64)
        zero = np.einsum("ij,ij->i", q64, q64) < 1e-24  # norm < 1e-12
        del q64
        if n and zero.any():
            raise ValueError(f"quats: zero-norm quaternion at row {int(np.argmax(zero))}")
        for k, v in self.extra.items():
            if np.asarray(v).shape != (n,):
                raise ValueError(f"extra[{k!r}]: expected shape [{n}], got {list(np.shape(v))}")
        for a in (self.means, self.quats, self.log_scales, self.opacity_logits, self.sh_dc,
                  self.sh_rest, self.pos_var):
            if a is not None:
                a.setflags(write=False)  # a map is a value: changes make a new map

    @classmethod
    def from_checked(cls, *, means: np.ndarray, quats: np.ndarray, log_scales: np.ndarray,
                     opacity_logits: np.ndarray, sh_dc: np.ndarray, sh_rest: np.ndarray | None = None,
                     pos_var: np.ndarray | None = None, extra: dict[str, np.ndarray] | None = None) -> SplatMap:
        """A map of arrays the caller has already checked (a reader that validated every row as
        it read them: float32, C-contiguous, the shapes below, finite, non-zero quaternions,
        pos_var >= 0): the shapes and dtypes are checked here, the values are not scanned again.
        The arrays become the map's (read-only)."""
        n = int(np.shape(means)[0])
        arrays = {"means": (means, (n, 3)), "quats": (quats, (n, 4)), "log_scales": (log_scales, (n, 3)),
                  "opacity_logits": (opacity_logits, (n,)), "sh_dc": (sh_dc, (n, 3))}
        if sh_rest is not None:
            arrays["sh_rest"] = (sh_rest, (n, int(np.shape(sh_rest)[1]) if np.ndim(sh_rest) == 2 else -1))
        if pos_var is not None:
            arrays["pos_var"] = (pos_var, (n,))
        for name, (a, shape) in arrays.items():
            if not (isinstance(a, np.ndarray) and a.dtype == np.float32 and a.shape == shape
                    and a.flags.c_contiguous) or (name == "sh_rest" and shape[1] % 3):
                raise ValueError(f"{name}: expected a C-contiguous float32 array of shape {list(shape)}, got "
                                 f"{getattr(a, 'dtype', type(a).__name__)} {list(np.shape(a))}")
        ext = dict(extra or {})
        for k, v in ext.items():
            if np.shape(v) != (n,):
                raise ValueError(f"extra[{k!r}]: expected shape [{n}], got {list(np.shape(v))}")
        out = object.__new__(cls)
        for name, value in (("means", means), ("quats", quats), ("log_scales", log_scales),
                            ("opacity_logits", opacity_logits), ("sh_dc", sh_dc), ("sh_rest", sh_rest),
                            ("pos_var", pos_var), ("extra", ext)):
            if isinstance(value, np.ndarray):
                value.setflags(write=False)  # a map is a value
            object.__setattr__(out, name, value)
        return out

    # ----- activated quantities (float64 math) -------------------------------------
    def __len__(self) -> int:
        return int(self.means.shape[0])

    @cached_property
    def unit_quats(self) -> np.ndarray:  # [N, 4] float64
        q = self.quats.astype(np.float64)
        out: np.ndarray = q / np.linalg.norm(q, axis=1, keepdims=True)
        return out

    @cached_property
    def scales(self) -> np.ndarray:  # [N, 3] float64, std-dev along principal axes [m]
        return np.exp(self.log_scales.astype(np.float64))

    @cached_property
    def opacities(self) -> np.ndarray:  # [N] float64 in (0, 1)
        return 1.0 / (1.0 + np.exp(-self.opacity_logits.astype(np.float64)))

    @cached_property
    def rotations(self) -> np.ndarray:  # [N, 3, 3] float64
        return quat_to_rotmat(self.unit_quats)

    @cached_property
    def covariances(self) -> np.ndarray:  # [N, 3, 3] float64, Sigma = R S S^T R^T
        rs = self.rotations * self.scales[:, None, :]
        out: np.ndarray = rs @ np.swapaxes(rs, 1, 2)
        return out

    @property
    def rgb(self) -> np.ndarray:  # [N, 3] float64, view-independent colour
        return np.clip(0.5 + SH_C0 * self.sh_dc.astype(np.float64), 0.0, 1.0)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return self.means.min(axis=0).astype(np.float64), self.means.max(axis=0).astype(np.float64)

    # ----- derived maps -------------------------------------------------------------
    def subset(self, index: np.ndarray) -> SplatMap:
        """The splats selected by a boolean mask or an index array, in that order."""
        index = np.asarray(index)
        def take(a: np.ndarray | None) -> np.ndarray | None:
            return None if a is None else a[index]

        return SplatMap(
            means=self.means[index], quats=self.quats[index], log_scales=self.log_scales[index],
            opacity_logits=self.opacity_logits[index], sh_dc=self.sh_dc[index],
            sh_rest=take(self.sh_rest), pos_var=take(self.pos_var),
            extra={k: np.asarray(v)[index] for k, v in self.extra.items()},
        )

    def with_pos_var(self, pos_var: np.ndarray | None) -> SplatMap:
        """The same map with another pos_var (validated: [N], finite, >= 0). The other arrays are
        this map's (already validated: not scanned again, which at millions of splats is most of
        a version switch), and so are its cached geometry (scales, rotations, covariances)."""
        out = object.__new__(SplatMap)
        for f in dataclasses.fields(self):
            object.__setattr__(out, f.name, getattr(self, f.name))
        pv = None
        if pos_var is not None:
            pv = _check_array("pos_var", pos_var, (), len(self))
            if (pv < 0).any():
                raise ValueError(f"pos_var: negative variance at row {int(np.argmax(pv < 0))}")
            if pv is pos_var or np.shares_memory(pv, pos_var):
                pv = pv if not pv.flags.writeable else pv.copy()  # a map is a value: never the caller's array
            pv.setflags(write=False)
        object.__setattr__(out, "pos_var", pv)
        for k in ("unit_quats", "scales", "opacities", "rotations", "covariances"):
            if k in self.__dict__:
                out.__dict__[k] = self.__dict__[k]
        return out

    def filter_opacity(self, min_opacity: float) -> SplatMap:
        """Drop splats with opacity below `min_opacity` (they do not occlude or collide)."""
        if not 0.0 <= min_opacity < 1.0:
            raise ValueError(f"min_opacity: expected a value in [0, 1), got {min_opacity}")
        return self if min_opacity == 0.0 else self.subset(self.opacities >= min_opacity)

    def transformed(self, scale: float = 1.0, rotation: np.ndarray | None = None,
                    translation: np.ndarray | None = None) -> SplatMap:
        """x -> scale * R x + t, applied to means, orientations and sizes (SH rest is kept as is)."""
        if not (np.isfinite(scale) and scale > 0):
            raise ValueError(f"scale: expected a positive finite number, got {scale}")
        R = np.eye(3) if rotation is None else np.asarray(rotation, dtype=np.float64)
        if R.shape != (3, 3) or not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
            raise ValueError("rotation: expected a 3x3 proper rotation matrix")
        t = np.zeros(3) if translation is None else np.asarray(translation, dtype=np.float64)
        if t.shape != (3,) or not np.isfinite(t).all():
            raise ValueError(f"translation: expected 3 finite numbers, got {t.tolist()}")
        means = scale * self.means.astype(np.float64) @ R.T + t
        q_r = rotmat_to_quat(R)
        quats = quat_multiply(np.broadcast_to(q_r, self.quats.shape), self.quats.astype(np.float64))
        log_scales = self.log_scales.astype(np.float64) + np.log(scale)
        pos_var = None if self.pos_var is None else self.pos_var.astype(np.float64) * scale**2
        return dataclasses.replace(self, means=means.astype(np.float32), quats=quats.astype(np.float32),
                                   log_scales=log_scales.astype(np.float32),
                                   pos_var=None if pos_var is None else pos_var.astype(np.float32))

    def equals(self, other: SplatMap) -> bool:
        """Bitwise equality of every stored array."""
        def same(a: np.ndarray | None, b: np.ndarray | None) -> bool:
            return bool(a is None and b is None) or (a is not None and b is not None and a.shape == b.shape
                                                 and a.dtype == b.dtype and np.array_equal(a, b))
        return (same(self.means, other.means) and same(self.quats, other.quats)
                and same(self.log_scales, other.log_scales)
                and same(self.opacity_logits, other.opacity_logits) and same(self.sh_dc, other.sh_dc)
                and same(self.sh_rest, other.sh_rest) and same(self.pos_var, other.pos_var)
                and self.extra.keys() == other.extra.keys()
                and all(same(np.asarray(self.extra[k]), np.asarray(other.extra[k])) for k in self.extra))

    @staticmethod
    def from_activated(means: np.ndarray, quats: np.ndarray, scales: np.ndarray, opacities: np.ndarray,
                       rgb: np.ndarray, pos_var: np.ndarray | None = None) -> SplatMap:
        """Build a map from activated values (scales in metres, opacity in (0,1), rgb in [0,1])."""
        scales = np.asarray(scales, dtype=np.float64)
        opac = np.clip(np.asarray(opacities, dtype=np.float64), 1e-6, 1 - 1e-6)
        if (scales <= 0).any():
            raise ValueError(f"scales: non-positive scale at row {int(np.argwhere(scales <= 0)[0][0])}")
        return SplatMap(means=np.asarray(means, np.float32), quats=np.asarray(quats, np.float32),
                        log_scales=np.log(scales).astype(np.float32),
                        opacity_logits=np.log(opac / (1 - opac)).astype(np.float32),
                        sh_dc=((np.asarray(rgb, np.float64) - 0.5) / SH_C0).astype(np.float32),
                        pos_var=pos_var)


def quat_to_rotmat(q: np.ndarray) -> np.ndarray:
    """Unit quaternions (w, x, y, z) [N, 4] -> rotation matrices [N, 3, 3]."""
    w, x, y, z = (q[..., i] for i in range(4))
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def rotmat_to_quat(R: np.ndarray) -> np.ndarray:
    """One rotation matrix [3, 3] -> unit quaternion (w, x, y, z)."""
    R = np.asarray(R, dtype=np.float64)
    tr = np.trace(R)
    if tr > 0:
        s = 2.0 * np.sqrt(1.0 + tr)
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    else:
        i = int(np.argmax(np.diag(R)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(1.0 + R[i, i] - R[j, j] - R[k, k])
        qs = [0.0] * 4
        qs[0] = (R[k, j] - R[j, k]) / s
        qs[1 + i] = 0.25 * s
        qs[1 + j] = (R[j, i] + R[i, j]) / s
        qs[1 + k] = (R[k, i] + R[i, k]) / s
        q = qs
    qa = np.array(q, dtype=np.float64)
    out: np.ndarray = qa / np.linalg.norm(qa)
    return out


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a * b of quaternions (w, x, y, z), broadcasting over leading axes."""
    aw, ax, ay, az = (a[..., i] for i in range(4))
    bw, bx, by, bz = (b[..., i] for i in range(4))
    return np.stack([aw * bw - ax * bx - ay * by - az * bz,
                     aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw], -1)
