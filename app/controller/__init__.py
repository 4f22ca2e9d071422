"""Robot and pose-source layers of the controller.

``robot`` (the interface, clocks, errors), ``kinematics`` (Pepper's right arm and hip),
``sim_pepper`` (the kinematic simulator), ``naoqi_pepper`` (a real Pepper through LibQi) and
``pose`` (MediaPipe and replayed pose sources). Import the submodules directly: qi and
mediapipe are loaded only by the modules that need them.
"""
