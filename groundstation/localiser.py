"""Global localisation: a vehicle's keyframe against the ground station's map.

The map is the mapper's `MAP/map.sqlite` (groundstation.mapdb): keyframes with their poses in
the map frame, their ORB features and the landmark each one measures, landmark positions after
the global bundle adjustment, and the place-recognition index (groundstation.place: vocabulary
tree, inverted file in the same file). Only the map's main component (the one holding its
first vehicle) is used: a vehicle the mapper could not merge has a frame of its own.

For one query keyframe (its ORB features and descriptors as the companion sends them; ORB
because OpenCV ships it free of patents, where the paper used SURF):

1. place recognition: its bag of words against the index, the top `top_n` map keyframes by
   tf-idf L1 score (Nister and Stewenius);
2. geometric verification of each candidate (groundstation.place.verify.verify_pnp): Hamming
   matches to the candidate's features that measure a landmark, P3P LO-RANSAC (PoseLib),
   Levenberg-Marquardt refinement on the inliers, acceptance on an inlier count and ratio.
   Once the vehicle is in the map (below) its predicted pose guides the matching and its
   rotation is a prior (the paper's lesson: the relative rotation predicts the matches);
3. the best verified candidate's inliers pooled with the landmarks of the other verified
   candidates, and the pose refined once more on all of them;
4. sanity: the camera above the landmarks it sees and the body within `max_tilt_deg` of level
   (the map is gravity-aligned and a multirotor flies near level); once the vehicle's track is
   held, the pose within `track_tol_m` / `track_tol_deg` of its prediction, or refused (a
   second refusal in a row restarts the track: the VO may have been reset).

The vehicle's track (`VehicleTrack`): from its first accepted localisation the ground station
holds the similarity from the vehicle's VO world to the map (rotation, translation and the VO
scale's correction), fitted to the 3-D/3-D pairs of its VO points and the map landmarks they
matched (Umeyama), then refined over the last `track_window` accepted localisations (camera
positions VO world -> map). It predicts the next keyframe's pose from its VO pose.

The answer is the body (IMU) pose T_map_body with a 6x6 covariance of (rotation, position)
and the vehicle's local-to-map similarity.
"""
from __future__ import annotations

import logging
import math
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from common.errors import SflyError
from companion.vo.features import PinholeCamera
from groundstation import mapdb
from groundstation.place.index import PlaceIndex, PlaceIndexError
from groundstation.place.verify import VerifyConfig, verify_pnp

log = logging.getLogger(__name__)


class LocaliserError(SflyError):
    """A map the localiser cannot use, or a query it cannot read."""


@dataclass(frozen=True)
class LocaliserConfig:
    top_n: int = 5
    min_score: float = 0.01
    verify: VerifyConfig = VerifyConfig(min_inliers=30, min_inlier_ratio=0.3, reproj_px=2.0)
    max_tilt_deg: float = 35.0          # the body's z axis against the map's down
    track_tol_m: float = 1.0            # an accepted pose against the track's prediction
    track_tol_deg: float = 5.0
    track_window: int = 10              # accepted localisations the VO-to-map similarity is fitted over
    stop_after: int = 2                 # verified candidates before the pooled refinement
    use_heightmap: bool = True          # features without a landmark get a point from MAP/heightmap.npy
    near_keyframes: int = 3             # tracked: map keyframes nearest the predicted view, before the index's


@dataclass
class Localisation:
    vehicle: str
    keyframe_id: int
    t_ns: int
    accepted: bool
    reason: str
    T_map_body: np.ndarray | None = None
    cov: np.ndarray | None = None                   # (6, 6) (rotation rad, position m) of the body, map frame
    inliers: int = 0
    candidates: int = 0
    map_keyframe: int | None = None                 # the map keyframe (mapdb id) it was verified against
    T_map_vo: np.ndarray | None = None              # the vehicle's VO-world-to-map similarity sR|t
    seconds: float = 0.0                            # wall time of this query (a figure, never a decision)


@dataclass
class VehicleTrack:
    """What the ground station holds of one vehicle: its VO-to-map similarity and the pairs it was fitted to."""
    S: np.ndarray | None = None                                  # (4, 4) sR|t, VO world -> map
    pairs: deque = field(default_factory=lambda: deque(maxlen=10))   # (p_vo camera, p_map camera, R_vo, R_map)
    refusals: int = 0
    accepted: int = 0
    restarts: int = 0

    def predict(self, T_vo_cam: np.ndarray) -> np.ndarray | None:
        """T_map_cam predicted from a VO pose (scale removed from the rotation)."""
        if self.S is None:
            return None
        s = float(np.cbrt(np.linalg.det(self.S[:3, :3])))
        T = np.eye(4)
        T[:3, :3] = self.S[:3, :3] / s @ T_vo_cam[:3, :3]
        T[:3, 3] = self.S[:3, :3] @ T_vo_cam[:3, 3] + self.S[:3, 3]
        return T


def umeyama(src: np.ndarray, dst: np.ndarray, with_scale: bool = True) -> np.ndarray:
    """The similarity sR|t (4x4) taking points src (N, 3) onto dst (N, 3) in least squares."""
    mu_s, mu_d = src.mean(axis=0), dst.mean(axis=0)
    A, B = src - mu_s, dst - mu_d
    U, D, Vt = np.linalg.svd(B.T @ A / len(src))
    E = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        E[2, 2] = -1
    R = U @ E @ Vt
    var = (A ** 2).sum() / len(src)
    s = float(np.trace(np.diag(D) @ E) / var) if with_scale and var > 0 else 1.0
    T = np.eye(4)
    T[:3, :3] = s * R
    T[:3, 3] = mu_d - s * R @ mu_s
    return T


def _angle_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    c = (np.trace(Ra.T @ Rb) - 1.0) / 2.0
    return math.degrees(math.acos(float(np.clip(c, -1.0, 1.0))))


class MapKeyframes:
    """The map's keyframes, features and landmarks, read once from map.sqlite (main component only)."""

    def __init__(self, con, name: str):
        rows = con.execute("SELECT id, name, component FROM vehicles ORDER BY id").fetchall()
        if not rows:
            raise LocaliserError(f"{name}: the map holds no vehicles")
        main = rows[0][2]
        self.vehicles = {r[1]: r[0] for r in rows if r[2] == main}
        self.left_out = [r[1] for r in rows if r[2] != main]
        vids = tuple(self.vehicles.values())
        lm = con.execute("SELECT id, x, y, z FROM landmarks ORDER BY id").fetchall()
        lm_ids = np.array([r[0] for r in lm], np.int64)
        lm_X = np.array([r[1:] for r in lm], float).reshape(-1, 3)
        self.by_vo: dict[tuple[str, int], int] = {}
        self.T_map_body: dict[int, np.ndarray] = {}
        self.px: dict[int, np.ndarray] = {}
        self.desc: dict[int, np.ndarray] = {}
        self.X: dict[int, np.ndarray] = {}            # a map point per feature (NaN: none)
        self.vehicle_of: dict[int, int] = {}
        self.cameras: dict[int, tuple] = {}            # vehicle id -> (PinholeCamera, T_body_cam)
        self.from_heightmap = 0
        from common.rotations import quat_to_dcm
        names = {v: k for k, v in self.vehicles.items()}
        marks = ','.join('?' * len(vids))
        for r in con.execute(f"SELECT id, width, height, fx, fy, cx, cy, distortion, T_body_cam FROM vehicles "
                             f"WHERE id IN ({marks})", vids):
            self.cameras[int(r[0])] = (PinholeCamera(r[1], r[2], r[3], r[4], r[5], r[6], np.frombuffer(r[7], "<f8")),
                                       np.frombuffer(r[8], "<f8").reshape(4, 4))
        q = f"SELECT k.id, k.vehicle_id, k.vo_id, k.tx, k.ty, k.tz, k.qw, k.qx, k.qy, k.qz, f.rows, f.keypoints, " \
            f"f.descriptors, f.landmark_ids FROM keyframes k JOIN features f ON f.keyframe_id = k.id " \
            f"WHERE k.vehicle_id IN ({marks})"
        for r in con.execute(q, vids):
            kid = int(r[0])
            T = np.eye(4)
            qq = np.array(r[6:10], float)
            T[:3, :3] = quat_to_dcm(qq / np.linalg.norm(qq))
            T[:3, 3] = r[3:6]
            px, desc, lids = mapdb.features_from_row(*r[10:14])
            X = np.full((len(px), 3), np.nan)
            has = lids > 0
            k = np.searchsorted(lm_ids, lids[has])
            ok = (k < len(lm_ids)) & (lm_ids[np.minimum(k, len(lm_ids) - 1)] == lids[has])
            X[np.flatnonzero(has)[ok]] = lm_X[k[ok]]
            self.by_vo[(names[int(r[1])], int(r[2]))] = kid
            self.T_map_body[kid] = T
            self.px[kid], self.desc[kid], self.X[kid] = px, desc, X
            self.vehicle_of[kid] = int(r[1])

    def _centres(self):
        """(ids, the ground point each map keyframe's camera looks at (its optical axis at its
        landmarks' median depth), camera heights above it)"""
        if getattr(self, "_look", None) is None:
            ids = np.array(sorted(self.T_map_body), np.int64)
            pts, hts = [], []
            for kid in ids:
                cam, T_bc = self.cameras[self.vehicle_of[kid]]
                T = self.T_map_body[kid] @ T_bc
                X = self.X[kid]
                X = X[np.isfinite(X[:, 0])]
                depth = float(np.median((X - T[:3, 3]) @ T[:3, 2])) if len(X) else 5.0
                pts.append(T[:3, 3] + depth * T[:3, 2])
                hts.append(depth)
            self._look = (ids, np.array(pts).reshape(-1, 3), np.array(hts))
        return self._look

    def looking_at(self, T_map_cam: np.ndarray, n: int) -> list[int]:
        """The n map keyframes whose views are centred nearest the ground point a camera pose looks at
        (horizontal distance, relative to the view's size), nearest first."""
        ids, pts, hts = self._centres()
        if not len(ids) or n <= 0:
            return []
        c, z = T_map_cam[:3, 3], T_map_cam[:3, 2]
        depth = float(np.median(hts)) if abs(z[2]) < 1e-3 else max(0.5, (float(np.median(pts[:, 2])) - c[2]) / z[2])
        g = c + depth * z
        d = np.linalg.norm(pts[:, :2] - g[:2], axis=1) / np.maximum(0.5 * (hts + depth), 0.5)
        return [int(ids[i]) for i in np.argsort(d)[:n]]

    def fill_from_heightmap(self, hm: np.ndarray, meta: dict, max_iter: int = 8, tol_m: float = 0.05) -> int:
        """A 3-D point for every feature without a landmark: its ray cast onto the height map (the
        dense map: heights up, NaN unobserved; `meta` its heightmap.json). Returns how many.

        The ray from the camera centre c along d (map frame, NED) meets the surface where
        c_z + l d_z = datum - h(c + l d): fixed-point iterations on l from the plane through the
        median observed height; a feature whose iteration does not settle within tol_m (a ray
        grazing a wall), leaves the map or meets an unobserved cell keeps no point."""
        n0, e0, cell, datum = meta["north0_m"], meta["east0_m"], meta["cell_m"], meta["datum_down_m"]
        H = np.asarray(hm, float)
        h_med = float(np.nanmedian(H)) if np.isfinite(H).any() else 0.0
        added = 0

        def height(P):
            i = np.rint((P[:, 0] - n0) / cell).astype(np.int64)
            j = np.rint((P[:, 1] - e0) / cell).astype(np.int64)
            ok = (i >= 0) & (i < H.shape[0]) & (j >= 0) & (j < H.shape[1])
            out = np.full(len(P), np.nan)
            out[ok] = H[i[ok], j[ok]]
            return out

        for kid, X in self.X.items():
            miss = ~np.isfinite(X[:, 0])
            if not miss.any():
                continue
            cam, T_bc = self.cameras[self.vehicle_of[kid]]
            T_mc = self.T_map_body[kid] @ T_bc
            x = cam.undistort(self.px[kid][miss])
            d = np.column_stack([x, np.ones(len(x))]) @ T_mc[:3, :3].T
            c = T_mc[:3, 3]
            with np.errstate(invalid="ignore", divide="ignore"):
                lam = np.where(d[:, 2] > 1e-3, (datum - h_med - c[2]) / d[:, 2], np.nan)
                for _ in range(max_iter):
                    P = c + lam[:, None] * d
                    lam_new = (datum - height(P) - c[2]) / d[:, 2]
                    step = np.abs(lam_new - lam) * np.linalg.norm(d, axis=1)
                    lam = lam_new
                P = c + lam[:, None] * d
                ok = np.isfinite(lam) & (lam > 0) & (step < tol_m)
            idx = np.flatnonzero(miss)[ok]
            X[idx] = P[ok]
            added += int(ok.sum())
        self.from_heightmap += added
        return added

    def __len__(self) -> int:
        return len(self.T_map_body)


class Localiser:
    """Localise keyframes of any vehicle against one map (see the module doc). Not thread-safe:
    one caller at a time (the ground server's localiser thread)."""

    def __init__(self, map_path: Path | str, conf: LocaliserConfig = LocaliserConfig()):
        path = Path(map_path)
        if path.is_dir():
            path = path / "map.sqlite"
        try:
            self.con = mapdb.open_map(path)
        except mapdb.MapFileError as exc:
            raise LocaliserError(str(exc)) from None
        self.path = path
        self.conf = conf
        try:
            self.index = PlaceIndex(self.con, create=False)
        except PlaceIndexError as exc:
            raise LocaliserError(f"{path}: {exc}") from None
        self.map = MapKeyframes(self.con, str(path))
        hm_path = path.parent / "heightmap.npy"
        if conf.use_heightmap and hm_path.is_file() and (path.parent / "heightmap.json").is_file():
            import json
            try:
                meta = json.loads((path.parent / "heightmap.json").read_text())
                self.map.fill_from_heightmap(np.load(hm_path, allow_pickle=False), meta)
            except (OSError, ValueError, KeyError) as exc:
                log.warning("%s: height map not used (%s)", hm_path, exc)
        self.tracks: dict[str, VehicleTrack] = {}
        self._image_kf: dict[int, int] = {}
        for (veh, vo_id), kid in self.map.by_vo.items():
            iid = self.index.image_id(veh, vo_id)
            if iid is not None:
                self._image_kf[iid] = kid
        if not self._image_kf:
            raise LocaliserError(f"{path}: the map's place index holds none of its keyframes")
        self.stats = {"queries": 0, "accepted": 0, "refused": {}}

    def close(self) -> None:
        self.con.close()

    def __enter__(self) -> Localiser:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def track(self, vehicle: str) -> VehicleTrack:
        return self.tracks.setdefault(vehicle, VehicleTrack(pairs=deque(maxlen=self.conf.track_window)))

    def _refuse(self, loc: Localisation, why: str) -> Localisation:
        loc.accepted, loc.reason = False, why
        key = why.split(":")[0]
        self.stats["refused"][key] = self.stats["refused"].get(key, 0) + 1
        return loc

    def localise(self, rec, camera: PinholeCamera, T_body_cam: np.ndarray) -> Localisation:
        """One keyframe record (companion.keyframes.KeyframeRecord) of a vehicle with `camera`."""
        w0 = time.perf_counter()
        self.stats["queries"] += 1
        loc = Localisation(rec.vehicle, rec.id, rec.t_ns, False, "")
        try:
            return self._localise(rec, camera, np.asarray(T_body_cam, float), loc)
        finally:
            loc.seconds = time.perf_counter() - w0
            if loc.accepted:
                self.stats["accepted"] += 1

    def _localise(self, rec, camera, T_bc, loc) -> Localisation:
        c = self.conf
        tr = self.track(rec.vehicle)
        if len(rec.desc) < c.verify.min_inliers:
            return self._refuse(loc, f"too few features: {len(rec.desc)}")
        bow = self.index.vocabulary.bow(rec.desc)
        cands = [cd for cd in self.index.query(bow, c.top_n * 2, min_score=c.min_score) if cd.image_id in self._image_kf]
        cands = cands[:c.top_n]
        loc.candidates = len(cands)
        if not cands and tr.S is None:
            return self._refuse(loc, "no candidate: nothing in the map looks alike")
        T_pred = tr.predict(rec.T_world_cam)                  # T_map_cam
        prior = None if T_pred is None else np.linalg.inv(T_pred)    # T_cam_map
        kids = [self._image_kf[cd.image_id] for cd in cands]
        if T_pred is not None:
            # tracked: the map keyframes that see the ground the prediction looks at come first
            near = [k for k in self.map.looking_at(T_pred, c.near_keyframes) if k not in kids]
            kids = near + kids
            loc.candidates = len(kids)
        verified = []
        for kid in kids:
            res = verify_pnp(rec.px, rec.desc, self.map.desc[kid], self.map.X[kid], camera, c.verify,
                             T_cam_world_prior=prior)
            if res.accepted:
                verified.append((res.n_inliers, kid, res))
                if len(verified) >= c.stop_after:
                    break
        if not verified:
            return self._refuse(loc, "not verified: no candidate passed the P3P check")
        verified.sort(key=lambda v: -v[0])
        n_inl, kid, res = verified[0]
        inl_q = res.inliers[:, 0]
        inl_X = self.map.X[kid][res.inliers[:, 1]]
        T_cw = res.T_cam_world
        if len(verified) > 1:
            # pool every verified candidate's inliers (one 3-D point per query feature) and refine once more
            pool: dict[int, np.ndarray] = {}
            for _, k2, r2 in verified:
                for qi, fi in r2.inliers:
                    pool.setdefault(int(qi), self.map.X[k2][fi])
            if len(pool) > n_inl:
                q_idx = np.array(sorted(pool), np.int64)
                X = np.array([pool[q] for q in q_idx])
                ident = np.column_stack([np.arange(len(q_idx)), np.arange(len(q_idx))])
                pooled = verify_pnp(rec.px[q_idx], rec.desc[q_idx], rec.desc[q_idx], X, camera, c.verify, matches=ident)
                if pooled.accepted and pooled.n_inliers >= n_inl:
                    res, T_cw = pooled, pooled.T_cam_world
                    inl_q, inl_X = q_idx[pooled.inliers[:, 0]], X[pooled.inliers[:, 1]]
        T_map_cam = np.linalg.inv(T_cw)
        T_map_body = T_map_cam @ np.linalg.inv(T_bc)
        loc.inliers, loc.map_keyframe = int(res.n_inliers), kid
        # sanity: level enough, above what it sees
        tilt = math.degrees(math.acos(float(np.clip(T_map_body[2, 2], -1.0, 1.0))))
        if tilt > c.max_tilt_deg:
            return self._refuse(loc, f"implausible attitude: tilted {tilt:.0f} deg")
        if len(inl_X) and np.median(inl_X[:, 2]) <= T_map_cam[2, 3]:
            return self._refuse(loc, "implausible position: below the ground it sees")
        # against the track
        if T_pred is not None:
            dp = float(np.linalg.norm(T_pred[:3, 3] - T_map_cam[:3, 3]))
            da = _angle_deg(T_pred[:3, :3], T_map_cam[:3, :3])
            if dp > c.track_tol_m or da > c.track_tol_deg:
                tr.refusals += 1
                if tr.refusals >= 2:
                    tr.S, tr.refusals = None, 0
                    tr.pairs.clear()
                    tr.restarts += 1
                return self._refuse(loc, f"off the track: {dp:.2f} m, {da:.1f} deg from the prediction")
        tr.refusals = 0
        self._update_track(tr, rec, T_map_cam, inl_q, inl_X)
        loc.accepted, loc.reason = True, "accepted"
        loc.T_map_body = T_map_body
        loc.cov = self._body_cov(res.cov, T_map_cam, T_bc)
        loc.T_map_vo = None if tr.S is None else tr.S.copy()
        tr.accepted += 1
        return loc

    def _update_track(self, tr: VehicleTrack, rec, T_map_cam, q_idx, X_map) -> None:
        T_vo_cam = rec.T_world_cam
        tr.pairs.append((T_vo_cam[:3, 3].copy(), T_map_cam[:3, 3].copy()))
        s = None
        if len(tr.pairs) >= 3:
            P = np.array([p[0] for p in tr.pairs])
            Q = np.array([p[1] for p in tr.pairs])
            spread_vo = np.linalg.norm(P - P.mean(axis=0), axis=1).max()
            spread_map = np.linalg.norm(Q - Q.mean(axis=0), axis=1).max()
            if spread_map > 1.0 and spread_vo > 1e-6:             # a metre of track fixes the scale
                S = umeyama(P, Q)
                s = float(np.cbrt(np.linalg.det(S[:3, :3])))
        if s is None:
            # the 3-D/3-D pairs of this keyframe's VO points and the map points they matched
            P_vo = rec.point_positions()[np.asarray(q_idx, np.int64)]
            ok = np.all(np.isfinite(P_vo), axis=1)
            if ok.sum() < 6:
                return
            S = umeyama(P_vo[ok], np.asarray(X_map)[ok])
            s = float(np.cbrt(np.linalg.det(S[:3, :3])))
        # the rotation from this keyframe's attitude (exact, where positions fix it poorly), the
        # translation through this keyframe's camera
        R = T_map_cam[:3, :3] @ T_vo_cam[:3, :3].T
        S = np.eye(4)
        S[:3, :3] = s * R
        S[:3, 3] = T_map_cam[:3, 3] - s * R @ T_vo_cam[:3, 3]
        tr.S = S

    @staticmethod
    def _body_cov(cov_cam, T_map_cam, T_bc) -> np.ndarray | None:
        """The camera's pose covariance (rotation, translation of T_cam_map, camera axes) as the body's
        (rotation, position) in the map frame (first order)."""
        if cov_cam is None:
            return None
        # a left perturbation Exp(d) of T_cam_map is a right one Exp(-d) of T_map_cam: attitude error
        # -R w in the map frame, position error -R v (first order); the camera's lever arm to the
        # body (a few cm) is left out
        R = T_map_cam[:3, :3]
        J = np.zeros((6, 6))
        J[:3, :3] = -R
        J[3:, 3:] = -R
        C = J @ cov_cam @ J.T
        return 0.5 * (C + C.T)
