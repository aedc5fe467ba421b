//! Kinematics and dynamics shared by controller and plant.
