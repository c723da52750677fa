# Fit the seven constants of the swinging cloth from its capture.
#   python -m fitting.synthetic examples/swing/truth.yaml examples/swing/data
#   python -m capture.run examples/swing/data
#   python -m fitting.run examples/swing/fabric.yaml
name: swing
output: ../../results/swing
capture: {path: data/capture_out}
cloth: {size: [0.63, 0.67], patches: [8, 8], density: 0.1}
scene:
  gravity: [0, 9.81, 0]
  handles:
    - {name: top-left, uv: [0.0, 0.0], radius: 0.01, fixed: true}
    - {name: top-right, uv: [0.63, 0.0], radius: 0.01, fixed: true}
initial_state: {velocity: zero}
# dt = 2.5 ms, twice the truth's: at 5 ms backward Euler's numerical damping changes the swing
# more than the constants can make up (the truth's own constants fit it worse than a k_stretch
# of 15), and the fit is far off; see fitting/README.md, "What limits a fit".
simulation: {dt: 0.0025, cg_tol: 1.0e-6}
fit:
  parameters:                     # each constant starts 3x off Table 3.1
    k_stretch: {init: 300, bounds: [1, 1.0e5]}
    k_shear: {init: 3.3, bounds: [0.01, 1.0e4]}
    k_bend: {init: 3.0e-5, bounds: [1.0e-8, 1.0e-2]}
    d_stretch: {init: 6.7, bounds: [1.0e-3, 1.0e4]}
    d_shear: {init: 6.0, bounds: [1.0e-4, 1.0e3]}
    d_bend: {init: 6.7e-7, bounds: [1.0e-10, 1.0e-3]}
    k_drag: {init: 0.3, bounds: [1.0e-4, 10]}
  loss:
    features: {weight: 1.0, noise_mm: 2.0}
    robust: {kind: huber, scale_mm: 6.0}
  # the stereo capture is a little small (its scale error, about -0.15 % here, would otherwise be
  # read as stiffness): fit a global scale and offset of the capture with the constants
  capture_calibration: true
