//! Simulated plant: robot physics, target and camera.
