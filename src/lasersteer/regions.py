"""Regions to treat, and their principal-axis geometry (paper §II-B, eq. 1-3).

A :class:`Region` is built from its contour (pixel centres of its boundary, as
OpenCV traces it). Following the paper, the centroid ``p_c`` and the
covariance ``C`` are those of the contour points (eq. 2-3), and ``A`` holds the
eigenvectors of ``C`` as rows, first principal direction first, so that
``p' = A (p - p_c)`` (eq. 1) and ``p = A^T p' + p_c`` (eq. 5).

The two *nodes* of a region (the paper's entry/exit candidates p_in, p_out)
are the exact intersections of the first principal axis with the contour
polyline. Node ``2k-1`` is the one on the negative side of the axis direction
``u``, node ``2k`` the one on its positive side; ``u`` is oriented so that it
points right (``u_x > 0``), or down when the axis is vertical.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from functools import cached_property

import cv2
import numpy as np
import shapely
from shapely.geometry import LineString

from .errors import MaskError

__all__ = ["Region", "regions_from_labels", "region_from_contour", "rasterise_region", "regions_to_labels"]


@dataclass(frozen=True, eq=False)
class Region:
    """One region to treat, in image pixels.

    Attributes:
        id: 1-based region number k (its nodes are 2k-1 and 2k).
        contour: (N, 2) outer boundary, pixel centres, in OpenCV's tracing order.
        holes: boundaries of holes inside the region, each (M, 2).
        area_px: area in pixels (pixel count when built from a mask).
        centroid: p_c, mean of the contour points (paper eq. 2), (2,).
        covariance: C, covariance of the contour points (paper eq. 3), (2, 2).
        axes: A, rows are the first and second principal directions (paper eq. 1).
        nodes: (2, 2) array: row 0 is node 2k-1, row 1 node 2k.
        length_px: l_i, extent of the contour along the first principal axis.
        width_px: h_i, extent of the contour along the second principal axis.
        score: the detector's confidence (0-1), or None for a region given by a label mask.
    """

    id: int
    contour: np.ndarray
    holes: tuple[np.ndarray, ...]
    area_px: float
    centroid: np.ndarray
    covariance: np.ndarray
    axes: np.ndarray
    nodes: np.ndarray
    length_px: float
    width_px: float
    _polygon: object = field(default=None, repr=False)
    #: The detector's confidence that this is a residue, 0-1 (None: given, not detected).
    score: float | None = None

    @property
    def axis(self) -> np.ndarray:
        """Unit vector u of the first principal axis, (2,)."""
        return self.axes[0]

    @property
    def node_ids(self) -> tuple[int, int]:
        """The paper's node numbers (2k-1, 2k) for this region (eq. 8)."""
        return 2 * self.id - 1, 2 * self.id

    @cached_property
    def polygon(self):
        """The region as a shapely geometry whose edges are the pixels' edges.

        The union of the region's pixel squares (see :func:`_pixel_polygon`): its area
        is the pixel count and 'strictly inside' means 'on a region pixel'.
        """
        if self._polygon is not None:
            return self._polygon
        return _pixel_polygon(self.contour, self.holes)

    def translated(self, dx_px: float, dy_px: float) -> "Region":
        """The same region moved by (dx, dy) pixels."""
        import shapely.affinity

        d = np.array([dx_px, dy_px], float)
        return dataclasses.replace(self, contour=self.contour + d, holes=tuple(h + d for h in self.holes),
                                   centroid=self.centroid + d, nodes=self.nodes + d,
                                   _polygon=shapely.affinity.translate(self.polygon, dx_px, dy_px))

    def to_pca(self, points: np.ndarray) -> np.ndarray:
        """Image points (N, 2) to the region's PCA frame, p' = A (p - p_c)."""
        return (np.asarray(points, float) - self.centroid) @ self.axes.T

    def from_pca(self, points: np.ndarray) -> np.ndarray:
        """PCA-frame points (N, 2) back to the image, p = A^T p' + p_c."""
        return np.asarray(points, float) @ self.axes + self.centroid

    def with_id(self, new_id: int) -> "Region":
        """The same region under another number."""
        return dataclasses.replace(self, id=new_id)


def rasterise_region(contour: np.ndarray, holes, shape_hw, offset_xy=(0, 0)) -> np.ndarray:
    """(H, W) uint8 mask of a region's pixels from its contour and holes (1 inside).

    ``offset_xy`` is the image position of the mask's pixel (0, 0). OpenCV traces
    a hole along the region pixels around it, so a hole is cleared inside and its
    trace kept.
    """
    off = np.asarray(offset_xy, np.int64)
    mask = np.zeros((int(shape_hw[0]), int(shape_hw[1])), np.uint8)
    pts = (np.round(np.asarray(contour, float).reshape(-1, 2)).astype(np.int64) - off).astype(np.int32)
    cv2.fillPoly(mask, [pts.reshape(-1, 1, 2)], 1)
    cv2.polylines(mask, [pts.reshape(-1, 1, 2)], True, 1)
    for h in holes:
        hp = (np.round(np.asarray(h, float).reshape(-1, 2)).astype(np.int64) - off).astype(np.int32).reshape(-1, 1, 2)
        cv2.fillPoly(mask, [hp], 0)
        cv2.polylines(mask, [hp], True, 1)
    return mask


def regions_to_labels(regions, shape_hw) -> np.ndarray:
    """Rasterise regions (contours and holes) into an (H, W) int32 label image of their ids."""
    out = np.zeros(shape_hw, np.int32)
    for r in regions:
        out[rasterise_region(r.contour, r.holes, shape_hw) > 0] = r.id
    return out


def _pixel_polygon(contour: np.ndarray, holes: tuple[np.ndarray, ...]):
    """Union of the region's pixel squares, rebuilt from its contour and holes.

    Pixel-exact: a point strictly inside lies on a region pixel (the one it
    rounds to), which is what the surgical-laser gate needs; the area equals the
    pixel count.
    """
    pts = np.round(np.asarray(contour, float).reshape(-1, 2)).astype(np.int64)
    lo = pts.min(axis=0) - 1
    size = pts.max(axis=0) - lo + 2
    mask = rasterise_region(contour, holes, (int(size[1]), int(size[0])), offset_xy=lo)
    # Each row's runs of pixels a..b-1 as one box: where the padded row steps up and down.
    steps = np.diff(np.pad(mask.astype(np.int8), ((0, 0), (1, 1))), axis=1)
    ys, a = np.nonzero(steps > 0)
    _, b = np.nonzero(steps < 0)  # row-major order pairs each run's end with its start
    x0, y0 = a - 0.5 + lo[0], ys - 0.5 + lo[1]
    boxes = shapely.box(x0, y0, b - 0.5 + lo[0], y0 + 1.0)
    # The boxes tile the region without overlap: a coverage union is exact and 8x faster. Pixels
    # touching only at a corner come apart in it, where the general union keeps one polygon.
    geom = shapely.coverage_union_all(boxes)
    if geom.geom_type == "MultiPolygon" and len(geom.geoms) > 1:
        geom = shapely.union_all(boxes)
    if geom.geom_type == "MultiPolygon" and len(geom.geoms) == 1:
        geom = geom.geoms[0]
    return geom


def _principal_axes(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    centroid = points.mean(axis=0)
    d = points - centroid
    cov = d.T @ d / len(points)
    evals, evecs = np.linalg.eigh(cov)
    if evals[-1] <= 1e-12:
        u = np.array([1.0, 0.0])
    else:
        u = evecs[:, -1]
    if u[0] < -1e-12 or (abs(u[0]) <= 1e-12 and u[1] < 0):
        u = -u
    v = np.array([-u[1], u[0]])
    return centroid, cov, np.vstack([u, v])


def _axis_nodes(contour: np.ndarray, centroid: np.ndarray, u: np.ndarray) -> np.ndarray:
    pts = contour
    t_all = (pts - centroid) @ u
    if len(pts) >= 2:
        reach = float(np.abs(pts - centroid).sum()) + 10.0
        line = LineString([centroid - reach * u, centroid + reach * u])
        ring = LineString(np.vstack([pts, pts[:1]]))
        inter = line.intersection(ring)
        coords = np.array(shapely.get_coordinates(inter)) if not inter.is_empty else np.empty((0, 2))
    else:
        coords = np.empty((0, 2))
    if len(coords) == 0:
        # The axis through p_c can miss a strongly curved region (a 'C' whose centroid lies in
        # its gap); then the contour points furthest along the axis are the best stand-ins.
        return np.vstack([pts[np.argmin(t_all)], pts[np.argmax(t_all)]]).astype(float)
    t = (coords - centroid) @ u
    return np.vstack([coords[np.argmin(t)], coords[np.argmax(t)]]).astype(float)


def region_from_contour(region_id: int, contour: np.ndarray, holes=(), area_px: float | None = None) -> Region:
    """Build a :class:`Region` from its outer contour (N, 2) in pixels.

    ``holes`` are the contours of holes inside it; ``area_px`` defaults to the
    area of its pixel polygon.
    """
    pts = np.asarray(contour, float).reshape(-1, 2)
    if len(pts) == 0:
        raise MaskError(f"region {region_id} has an empty contour; give at least one point")
    if not np.all(np.isfinite(pts)):
        raise MaskError(f"region {region_id} has non-finite contour coordinates")
    holes = tuple(np.asarray(h, float).reshape(-1, 2) for h in holes)
    centroid, cov, axes = _principal_axes(pts)
    nodes = _axis_nodes(pts, centroid, axes[0])
    pca = (pts - centroid) @ axes.T
    length = float(np.ptp(pca[:, 0]))
    width = float(np.ptp(pca[:, 1]))
    poly = _pixel_polygon(pts, holes)
    area = float(poly.area) if area_px is None else float(area_px)
    return Region(int(region_id), pts, holes, area, centroid, cov, axes, nodes, length, width, poly)


def _component_contours(mask: np.ndarray) -> tuple[np.ndarray, list[np.ndarray]]:
    # One zero pixel of padding: contours of components touching the image border must close.
    padded = cv2.copyMakeBorder(mask, 1, 1, 1, 1, cv2.BORDER_CONSTANT, value=0)
    contours, hierarchy = cv2.findContours(padded, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_NONE)
    hierarchy = hierarchy.reshape(-1, 4)
    outer = [i for i in range(len(contours)) if hierarchy[i][3] < 0]
    # An 8-connected component has exactly one outer boundary; keep the largest if OpenCV disagrees.
    main = max(outer, key=lambda i: len(contours[i]))
    holes = [contours[i].reshape(-1, 2).astype(float) - 1 for i in range(len(contours)) if hierarchy[i][3] == main]
    return contours[main].reshape(-1, 2).astype(float) - 1, holes


def label_components(mask: np.ndarray):
    """8-connected components of a mask: OpenCV's (n, labels, stats, centroids), labels 0 for the background.

    Labels are 16-bit where they fit (fewer foreground pixels than 65535): OpenCV's statistics then
    take a third of the time (1.3 against 3.4 ms on a 768x576 frame).
    """
    m = mask if mask.dtype == np.uint8 else mask.astype(np.uint8)
    ltype = cv2.CV_16U if cv2.countNonZero(m) < 65535 else cv2.CV_32S
    return cv2.connectedComponentsWithStats(m, connectivity=8, ltype=ltype)


def regions_from_labels(labels: np.ndarray) -> list[Region]:
    """Regions from a label image: every 8-connected component of one non-zero value is a region.

    Different non-zero values separate regions that touch. Ids 1..n follow the
    centroids in reading order (top to bottom, then left to right).

    Raises:
        MaskError: the array is not a 2-D integer/bool mask, has no region, or is all foreground.
    """
    arr = np.asarray(labels)
    if arr.ndim != 2 or arr.size == 0:
        raise MaskError(f"label mask must be a non-empty 2-D array, got shape {arr.shape}")
    if arr.dtype == bool:
        arr = arr.astype(np.uint8)
    if not np.issubdtype(arr.dtype, np.integer):
        raise MaskError(f"label mask must hold integer labels, got dtype {arr.dtype}")
    if not arr.any():
        raise MaskError("label mask is empty: no non-zero pixel, so there is nothing to treat")
    if arr.all() and len(np.unique(arr)) == 1:
        raise MaskError("label mask is all foreground: every pixel is one region; is the mask inverted?")
    found = []
    for value in np.unique(arr[arr != 0]):
        binary = (arr == value).astype(np.uint8)
        n, comp, stats, _ = label_components(binary)
        for c in range(1, n):
            x, y, w, h, area = stats[c]
            crop = (comp[y : y + h, x : x + w] == c).astype(np.uint8)
            contour, holes = _component_contours(crop)
            offset = np.array([x, y], float)
            found.append(region_from_contour(0, contour + offset, [hh + offset for hh in holes], float(area)))
    found.sort(key=lambda r: (r.centroid[1], r.centroid[0]))
    return [r.with_id(i + 1) for i, r in enumerate(found)]
