"""The streaming engines, all behind one interface: exact VIFT (``vift``), the inertial filter (``inertial``), the
fused VIO (``fused``), the offline runner (``offline``), and how a network runs on this CPU (``precision``,
``onednn``)."""
