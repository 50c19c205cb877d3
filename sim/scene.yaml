# The scene in front of the WAM (base frame B: the mounting plane, x forward, z up; metres).
# In the ready pose q = (0, 0.6, 0, 1.9, 0, 0, 0) the cameras sit ~0.66 m forward,
# 0.43 m up, looking 53 deg down, so the targets below are 0.45-0.65 m in front of them.
table:
  # The robot is mounted on the table: its top is the mounting plane.
  top_height: 0.0
  # Centre (x, y) and size (x, y) of the table top.
  centre: [0.75, 0.0]
  size: [1.9, 1.7]
  texture:
    # A desaturated grey texture (checker + smooth noise), made with numpy at start-up.
    pixels: 512
    checker: 0.1        # side of a checker square (m)
    grey: [80, 180]     # darkest and brightest grey level
    seed: 7
# Small saturated spheres of distinct hues: easy for a colour-blob tracker.
# position: the sphere's centre; pedestal: height of a grey block under it (0: none).
targets:
  - {name: red, rgb: [0.90, 0.05, 0.05], position: [0.90, 0.11, 0.012], radius: 0.012}
  - {name: green, rgb: [0.05, 0.80, 0.05], position: [0.92, -0.10, 0.012], radius: 0.012}
  - {name: blue, rgb: [0.05, 0.15, 0.95], position: [1.06, 0.03, 0.012], radius: 0.012}
  - {name: yellow, rgb: [0.92, 0.85, 0.05], position: [1.10, 0.16, 0.072], radius: 0.012,
     pedestal: 0.06}
  - {name: magenta, rgb: [0.90, 0.05, 0.85], position: [1.08, -0.14, 0.012], radius: 0.012}
  - {name: cyan, rgb: [0.05, 0.85, 0.90], position: [0.98, -0.01, 0.052], radius: 0.012,
     pedestal: 0.04}
lighting:
  # TinyRenderer's light: mostly ambient, no specular highlights (they would be
  # white spots inside the coloured blobs).
  direction: [0.4, 0.3, 1.0]
  ambient: 0.65
  diffuse: 0.4
  specular: 0.0
