"""Instance segmentation of vehicles, two-wheelers and pedestrians.

Mask R-CNN (torchvision) whose coarse 28x28 masks are refined PointRend-style
(:mod:`~autolabel.segmentation.pointrend`), trained on any source with instance ground
truth (:mod:`~autolabel.segmentation.train`), evaluated by per-class pixel IoU,
Hungarian-matched mask IoU and boundary F-score (:mod:`~autolabel.segmentation.metrics`,
:mod:`~autolabel.segmentation.evaluate`),
drawn by :mod:`~autolabel.segmentation.overlay`. Detector labels become d3nav classes
through :mod:`~autolabel.segmentation.classmap`.
"""
