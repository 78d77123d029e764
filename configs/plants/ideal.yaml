# The ideal plant (every element off): rigid frictionless joints, the commanded torque at once, a calibrated
# arm and part, the true contact force as the F/T reading, a perfect wheel. The same as no preset at all.
# Use: `grind sim CONFIG --plant ideal`, or `plant: {preset: ideal}` in a config.
plant: {}
