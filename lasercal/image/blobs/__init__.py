"""Sub-pixel centres of round targets (spheres, flat disks) in one image, with covariances.

Three jobs, one module each, in the order a detection uses them:

- :mod:`.candidates` -- where a round blob may be: :func:`dog_candidates` (scale-normalised difference of
  Gaussians, both polarities) and :func:`quick_circle` (the cheap roundness test of a seed);
- :mod:`.silhouette` -- sub-pixel edges of the outline and the 3D silhouette models fitted to them:
  :func:`blob_edges`, then :func:`fit_models` (sphere: tangent cone, whose axis is the direction of the true 3D
  centre; disk: a circle of known radius, both tilts) giving a :class:`BlobFit`; :func:`fit_blob` does both;
- :mod:`.sphere_pixels` -- visible spheres, whose shaded side leaves too few clean edges: the whole window fitted
  as an image of a lit sphere, :func:`fit_sphere_pixels`.

:func:`lasercal.image.detect.detect_targets` composes them; it is the entry point for a whole image.
"""

from .candidates import BlobSeed, dog_candidates, quick_circle
from .silhouette import BlobFit, blob_edges, cone_outline, disk_outline, fit_blob, fit_cone, fit_disk, fit_models
from .sphere_pixels import fit_sphere_pixels

__all__ = ["BlobFit", "BlobSeed", "blob_edges", "cone_outline", "disk_outline", "dog_candidates", "fit_blob",
           "fit_cone", "fit_disk", "fit_models", "fit_sphere_pixels", "quick_circle"]
