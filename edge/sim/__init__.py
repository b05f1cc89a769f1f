"""The simulator (in progress): track files, the car's motion, and an expert driver.

Pure numpy so far; rendering (pybullet) and the runtime devices come next.
"""
