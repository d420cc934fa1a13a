"""Image-side measurements without a network: the camera model (``camera``), the network's image preprocessing
(``preprocess``), road-plane speed (``road_plane``) and the standstill disparity (``standstill``)."""
