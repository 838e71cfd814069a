"""Sensors y = h(x, d^y): the procedural runway camera, the published GAN camera, and sensor models given as
networks with their offline cell tables and the camera-model state bounder."""
