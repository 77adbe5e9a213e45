"""Camera renderer of the simulator: a :class:`World` and a vehicle pose in; an RGB frame, its
BDD100K drivable-area label and its traffic-light labels out. Pure numpy + OpenCV, one core.

How a frame is made:

1. Ground. Every pixel's ray (precomputed in the camera frame) meets the terrain: the tangent
   plane under the camera first, then Newton steps on a height/gradient raster. The colour comes
   from the mip atlas of top-down rasters (:mod:`.ground`), blended between the two levels that
   bracket the pixel's ground footprint, so far ground is smooth rather than aliased.
2. Objects. Boxes (buildings with rows of windows, cars with glass and wheels, poles, mast arms),
   trees (a trunk and a crown of overlapping discs), traffic-light housings with three lamps, and
   the frame's movers are drawn far to near into an object-id buffer. Two objects whose images
   overlap are ordered by a plane that separates them (a footprint edge normal or the vertical),
   which is exact for upright boxes that do not intersect; the pairs are then sorted
   topologically. Faces are clipped at the near plane before projection, so nothing behind the
   camera is ever drawn. Every id carries its sun-shaded colour and its plane (inverse depth is
   affine in the pixel coordinates), so that an object behind a hill crest loses to the ground
   pixel by pixel, and haze follows each pixel's own distance.
3. Labels. Road-lanelet outlines (the map's own lane borders) are clipped, projected and filled in
   the image: every road lanelet as *alternative*, then the direct ones on top. Pixels whose
   visible point is not road ground (sky, objects, sidewalk) become *background*. Label edges are
   therefore the projected lane borders themselves (OpenCV's fill rounds spans to whole pixels:
   within about half a pixel). Lanelets that fold over a hill crest in the image are filled by
   their visible triangles only.
4. Light and camera. Face shading by the sun, baked ground shadows scaled by the frame's shadow
   strength, haze with distance, a sky gradient, exposure and white balance, glowing lit lamps,
   linear motion blur and Gaussian sensor noise; JPEG in :func:`encode_jpeg`.

Deterministic: the same world, seed, pose and arguments give the same bytes.
"""

from .appearance import Appearance, kelvin_rgb
from .common import (
                     INSTANCE_STRIDE,
                     KIND_BOX,
                     KIND_LIGHT,
                     KIND_MOVER,
                     KIND_TREE,
                     LIGHT_COLORS,
                     LIGHT_RANGE,
                     LightLabel,
                     RenderedFrame,
                     decode_instance,
                     encode_jpeg,
                     instance_code,
)
from .geometry import box_corners, clip_near, face_normals, linear_blur, paint_order, project, zipper
from .renderer import Renderer

__all__ = ["Appearance", "kelvin_rgb", "INSTANCE_STRIDE", "KIND_BOX", "KIND_LIGHT", "KIND_MOVER", "KIND_TREE",
           "LIGHT_COLORS", "LIGHT_RANGE", "LightLabel", "RenderedFrame", "decode_instance", "encode_jpeg",
           "instance_code", "box_corners", "clip_near", "face_normals", "linear_blur", "paint_order", "project",
           "zipper", "Renderer"]
