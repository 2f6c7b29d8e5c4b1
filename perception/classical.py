"""Classical depth-based instance segmentation of parts lying in a bin (the baseline segmenter).

No learning: the bin floor is found as a plane in inverse depth (for a pinhole camera a plane's 1/z is
affine in the pixel coordinates, so the floor is fitted without intrinsics), everything standing
clear of the floor is foreground, and the foreground is cut into instances along

1. depth discontinuities (an overlapping part's rim is a step in depth),
2. grey-level edges (two touching parts at the same height still show a seam),
3. narrow necks between blobs (watershed on the distance transform),

then small fragments are dropped and cut pixels are given back to the nearest instance. Given the
area one part covers (`part_area_m2`), an instance larger than `plane_split_share` of it is tested
for two planes (RANSAC in inverse depth): two parts lying one on the other at different tilts meet
where their depths agree, with no rim between them, and one plane does not explain both.

Limitations (stated, measured in bench/perception.py against the Mask R-CNN): parts stacked flat on
top of each other with no visible rim merge; a strongly curved part can be split in two.

Callers should blank (NaN) the depth outside the region of interest (the bin's inner area).
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .segmenter import Instance, check_inputs


@dataclass
class ClassicalParams:
    min_height_m: float = 0.002  # pixels this far above the floor plane are foreground
    depth_step_m: float = 0.004  # a depth jump this large between neighbours is an edge
    canny_low: int = 25
    canny_high: int = 70
    use_grey_edges: bool = True
    min_area_px: int = 150
    neck_ratio: float = 0.45  # watershed markers: distance transform above this share of the max
    ransac_iters: int = 200
    floor_tolerance_m: float = 0.0015
    seed: int = 0
    normal_step_deg: float = 25.0  # a surface crease this sharp (two tilted parts meeting) is an edge
    merge_area_px: int = 900  # fragments smaller than this join the neighbour they continue smoothly
    # two-plane split (segment(part_area_m2=...)): instances above this share of a part's area
    # are tested; each plane must keep >= plane_split_px pixels, plane_fit_share of them within
    # plane_tolerance_m of it (an insole's surface lies within ~2.2 mm rms of its plane)
    plane_split_share: float = 0.6
    plane_tolerance_m: float = 0.003
    plane_split_px: int = 600
    plane_fit_share: float = 0.8
    plane_ransac_iters: int = 150


class ClassicalSegmenter:
    """Depth-and-edge based segmenter implementing `perception.segmenter.Segmenter`."""

    label = "part"

    def __init__(self, params: ClassicalParams | None = None) -> None:
        self.params = params or ClassicalParams()

    # --- floor ------------------------------------------------------------------------------------
    def fit_floor(self, depth: np.ndarray) -> np.ndarray | None:
        """Per-pixel depth (m) of the dominant far plane, or None if it cannot be fitted."""
        p = self.params
        h, w = depth.shape
        valid = np.isfinite(depth) & (depth > 0)
        if valid.sum() < 50:
            return None
        v, u = np.nonzero(valid)
        z = depth[v, u]
        far = z >= np.quantile(z, 0.6)  # the floor is the far part of the scene
        uf, vf, inv = u[far].astype(float), v[far].astype(float), 1.0 / z[far]
        rng = np.random.default_rng(p.seed)
        a_full = np.stack([uf, vf, np.ones_like(uf)], axis=1)
        best, best_count = None, -1
        for _ in range(p.ransac_iters):
            idx = rng.choice(len(uf), 3, replace=False)
            try:
                coef = np.linalg.solve(a_full[idx], inv[idx])
            except np.linalg.LinAlgError:
                continue
            zf = 1.0 / np.maximum(a_full @ coef, 1e-6)
            count = int((np.abs(zf - 1.0 / inv) < p.floor_tolerance_m).sum())
            if count > best_count:
                best, best_count = coef, count
        if best is None:
            return None
        zf = 1.0 / np.maximum(a_full @ best, 1e-6)
        inliers = np.abs(zf - 1.0 / inv) < p.floor_tolerance_m
        coef, *_ = np.linalg.lstsq(a_full[inliers], inv[inliers], rcond=None)
        uu, vv = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
        return 1.0 / np.maximum(coef[0] * uu + coef[1] * vv + coef[2], 1e-6)

    # --- segmentation -----------------------------------------------------------------------------
    def segment(self, grey: np.ndarray, depth: np.ndarray, focal_px: float | None = None,
                bright_min: int | None = None, part_area_m2: float | None = None) -> list[Instance]:
        """Instances of the image. `focal_px`: the camera's focal length in pixels, for the
        crease test's slopes (unknown: ~1.2 x the image width, which a crop would get wrong).
        `bright_min`: pixels at least this bright are foreground too, however little they stand
        above the floor (a pale part lying flat on a dark mat is 2-9 mm above it, within a
        stereo camera's noise at 1.3 m: depth alone found it in two small pieces).
        `part_area_m2`: the area one whole part covers seen from above; instances larger than
        `plane_split_share` of it that two planes explain and one does not are cut in two."""
        check_inputs(grey, depth)
        p = self.params
        floor = self.fit_floor(depth)
        if floor is None:
            return []
        valid = np.isfinite(depth)
        d = np.where(valid, depth, floor)
        foreground = valid & (floor - d > p.min_height_m)
        if bright_min:
            g = grey if grey.ndim == 2 else cv2.cvtColor(grey, cv2.COLOR_RGB2GRAY)
            foreground |= valid & (cv2.GaussianBlur(g, (5, 5), 0) >= bright_min)

        # depth-step edges on a median-filtered depth (a stereo camera's per-pixel noise at 1-1.5 m is
        # a few mm, as large as the rim of an overlapping part): max difference to the 4 neighbours
        d = cv2.medianBlur(d.astype(np.float32), 5)
        step = np.zeros_like(d)
        step[:, 1:] = np.maximum(step[:, 1:], np.abs(np.diff(d, axis=1)))
        step[1:, :] = np.maximum(step[1:, :], np.abs(np.diff(d, axis=0)))
        edges = step > p.depth_step_m
        if p.normal_step_deg > 0:
            edges |= self._crease_edges(d, p.normal_step_deg, focal_px)
        if p.use_grey_edges:
            g = cv2.GaussianBlur(grey, (5, 5), 0)
            edges |= cv2.Canny(g, p.canny_low, p.canny_high) > 0
        edges |= ~valid
        edges = cv2.dilate(edges.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0

        core = (foreground & ~edges).astype(np.uint8)
        core = cv2.morphologyEx(core, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
        labels = self._split_necks(core)

        # give cut pixels back to the nearest instance (within the foreground only)
        labels = self._grow(labels, foreground)
        labels = self._merge_fragments(labels, d)
        if part_area_m2:
            labels = self._split_two_planes(labels, np.where(valid, d, np.nan),
                                            p.plane_split_share * part_area_m2,
                                            focal_px or 1.2 * d.shape[1])
        instances = []
        for lab in range(1, labels.max() + 1):
            mask = labels == lab
            area = int(mask.sum())
            if area < p.min_area_px:
                continue
            contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL,
                                           cv2.CHAIN_APPROX_SIMPLE)
            hull_area = max(cv2.contourArea(cv2.convexHull(max(contours, key=cv2.contourArea))), 1.0)
            solidity = min(1.0, area / hull_area)
            instances.append(Instance.from_mask(mask, score=0.5 + 0.5 * solidity, label=self.label))
        instances.sort(key=lambda i: (-i.score, -i.area))
        return instances

    @staticmethod
    def _crease_edges(d: np.ndarray, threshold_deg: float,
                      focal_px: float | None = None) -> np.ndarray:
        """Pixels where the surface normal turns sharply: where two touching parts at the same
        height meet at different tilts. Normals from the gradient of the smoothed depth, with the
        pixel footprint (depth / focal length) cancelling out to first order: use relative slope."""
        ds = cv2.GaussianBlur(d, (7, 7), 1.5)
        gx = cv2.Sobel(ds, cv2.CV_32F, 1, 0, ksize=5) / 128.0
        gy = cv2.Sobel(ds, cv2.CV_32F, 0, 1, ksize=5) / 128.0
        # slope in metres of depth per metre across: pixel pitch = depth / f (f ~ 1.2 * width when
        # the caller does not know it)
        pitch = np.maximum(ds, 1e-3) / (focal_px or 1.2 * d.shape[1])
        nx, ny = -gx / pitch, -gy / pitch
        norm = np.sqrt(nx * nx + ny * ny + 1.0)
        n = np.stack([nx / norm, ny / norm, 1.0 / norm], axis=-1)
        cos_lim = np.cos(np.radians(threshold_deg))
        step = 3  # compare normals 3 px apart
        crease = np.zeros(d.shape, bool)
        dot_x = np.sum(n[:, step:] * n[:, :-step], axis=-1)
        dot_y = np.sum(n[step:, :] * n[:-step, :], axis=-1)
        crease[:, step:] |= dot_x < cos_lim
        crease[step:, :] |= dot_y < cos_lim
        return crease

    def _split_necks(self, core: np.ndarray) -> np.ndarray:
        """Label connected blobs; split a blob with a narrow neck by watershed on its distance map."""
        p = self.params
        n, labels = cv2.connectedComponents(core, connectivity=4)
        out = np.zeros_like(labels)
        next_label = 1
        for lab in range(1, n):
            blob = (labels == lab).astype(np.uint8)
            if blob.sum() < p.min_area_px:
                continue
            dist = cv2.distanceTransform(blob, cv2.DIST_L2, 5)
            peaks = (dist > p.neck_ratio * dist.max()).astype(np.uint8)
            m, markers = cv2.connectedComponents(peaks, connectivity=8)
            if m <= 2:
                out[blob > 0] = next_label
                next_label += 1
                continue
            ws_markers = markers.astype(np.int32)
            ws_markers[blob == 0] = 0
            img = cv2.cvtColor((255 - np.clip(dist / dist.max() * 255, 0, 255)).astype(np.uint8),
                               cv2.COLOR_GRAY2BGR)
            cv2.watershed(img, ws_markers)
            for k in range(1, m):
                part = (ws_markers == k) & (blob > 0)
                if part.sum() >= p.min_area_px // 2:
                    out[part] = next_label
                    next_label += 1
        return out

    def _merge_fragments(self, labels: np.ndarray, d: np.ndarray) -> np.ndarray:
        """Join each small fragment to the neighbour it shares the most border with, if the depth
        is continuous across that border (a curved part cut by a crease, not a part on a part)."""
        p = self.params
        out = labels.copy()
        kernel = np.ones((3, 3), np.uint8)
        for _ in range(3):
            ids, areas = np.unique(out[out > 0], return_counts=True)
            small = [i for i, a in zip(ids, areas) if a < p.merge_area_px]
            changed = False
            for lab in sorted(small, key=lambda i: areas[list(ids).index(i)]):
                m = out == lab
                if not m.any():
                    continue
                ring = (cv2.dilate(m.astype(np.uint8), kernel, iterations=2) > 0) & ~m
                neigh = out[ring]
                neigh = neigh[(neigh > 0) & (neigh != lab)]
                if len(neigh) == 0:
                    continue
                best = np.bincount(neigh).argmax()
                border_me = m & (cv2.dilate((out == best).astype(np.uint8), kernel, iterations=2) > 0)
                border_it = (out == best) & ring
                if border_me.sum() < 3 or border_it.sum() < 3:
                    continue
                if abs(float(np.median(d[border_me])) - float(np.median(d[border_it]))) < p.depth_step_m:
                    out[m] = best
                    changed = True
            if not changed:
                break
        return out

    def _split_two_planes(self, labels: np.ndarray, d: np.ndarray, min_area_m2: float,
                          focal_px: float) -> np.ndarray:
        """Cut each instance of at least `min_area_m2` (projected, (z/f)^2 per pixel) in two
        where two planes explain it: the first plane's RANSAC fit leaves at least
        `plane_split_px` pixels off it, a second plane fits those, every pixel goes to the
        nearer plane, and each side (its largest connected piece) keeps `plane_split_px` pixels,
        `plane_fit_share` of them within `plane_tolerance_m` of its plane. Pixels of a side off
        its largest piece go back to the nearest instance (`_grow`)."""
        p = self.params
        out = labels.copy()
        next_label = int(labels.max()) + 1
        rng = np.random.default_rng(p.seed)
        for lab in range(1, int(labels.max()) + 1):
            mask = labels == lab
            z = d[mask]
            z = z[np.isfinite(z)]
            if len(z) < 2 * p.plane_split_px or float(np.sum((z / focal_px) ** 2)) < min_area_m2:
                continue
            sides = self._two_planes(mask, d, rng)
            if sides is None:
                continue
            out[mask] = 0
            out[sides[0]] = lab
            out[sides[1]] = next_label
            next_label += 1
            out = np.where(mask & (out == 0), self._grow(out, mask), out)
        return out

    def _two_planes(self, mask: np.ndarray, d: np.ndarray,
                    rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray] | None:
        p = self.params
        v, u = np.nonzero(mask & np.isfinite(d) & (d > 0))
        z = d[v, u].astype(float)
        A = np.stack([u.astype(float), v.astype(float), np.ones(len(u))], axis=1)
        tol = p.plane_tolerance_m

        def residual(coef, rows):
            return np.abs(1.0 / np.maximum(A[rows] @ coef, 1e-6) - z[rows])

        def ransac(rows):
            rows = np.flatnonzero(rows)
            if len(rows) < 3:
                return None
            best, best_n = None, -1
            for _ in range(p.plane_ransac_iters):
                pick = rng.choice(rows, 3, replace=False)
                try:
                    coef = np.linalg.solve(A[pick], 1.0 / z[pick])
                except np.linalg.LinAlgError:
                    continue
                n = int((residual(coef, rows) < tol).sum())
                if n > best_n:
                    best, best_n = coef, n
            if best is None:
                return None
            inliers = rows[residual(best, rows) < tol]
            coef, *_ = np.linalg.lstsq(A[inliers], 1.0 / z[inliers], rcond=None)
            return coef

        everything = np.ones(len(z), bool)
        first = ransac(everything)
        if first is None:
            return None
        r1 = residual(first, everything)
        off = r1 >= tol
        if off.sum() < p.plane_split_px:
            return None     # one plane explains it
        second = ransac(off)
        if second is None:
            return None
        r2 = residual(second, everything)
        sides = []
        for side, r in ((r1 <= r2, r1), (r2 < r1, r2)):
            if side.sum() < p.plane_split_px or (r[side] < tol).mean() < p.plane_fit_share:
                return None
            m = np.zeros(mask.shape, np.uint8)
            m[v[side], u[side]] = 1
            m = cv2.morphologyEx(m, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
            n, lab = cv2.connectedComponents(m, connectivity=4)
            if n < 2:
                return None
            sizes = np.bincount(lab.ravel())[1:]
            k = int(np.argmax(sizes))
            if sizes[k] < p.plane_split_px:
                return None
            sides.append(lab == k + 1)
        return sides[0], sides[1]

    @staticmethod
    def _grow(labels: np.ndarray, allowed: np.ndarray, iterations: int = 6) -> np.ndarray:
        out = labels.copy()
        kernel = np.ones((3, 3), np.uint8)
        for _ in range(iterations):
            unassigned = (out == 0) & allowed
            if not unassigned.any():
                break
            grown = cv2.dilate(out.astype(np.float32), kernel).astype(out.dtype)
            out = np.where(unassigned & (grown > 0), grown, out)
        return out
