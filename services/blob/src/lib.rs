//! IR blob camera driver: frames from V4L2, image files or a simulated camera, threshold/morphology/connected components, sub-pixel LED centroids published as raw optical samples
