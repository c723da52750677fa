# A Cusick drape capture: one fabric's drops (OBJ drapes in the dataset's form and/or their
# top-view silhouettes), fitted jointly: shared constants, each drop its own static equilibrium.
#   export CUSICK_DATA=/path/to/cusick-cmp       # the dataset's folder; it stays where it is
#   python -m fitting.run examples/cusick/drape.yaml        (or python -m fitting.drape.run ...)
# Every key: fitting/README.md, section "drape".
drape:
  name: fabric-1
  root: ${CUSICK_DATA}/fabric-1          # the path the user sets
  density: 0.2                           # kg/m², the user's: a static drape fixes k/ρ only
  disc_radius: 0.09                      # m; vertices with (u,v) radius ≤ it are held at z = 0
  vt_offset: auto                        # the dataset's first vt line is a dummy 0 0
  meshes: "meshes/*.obj"                 # paired with the silhouettes by file stem
  silhouettes: "silhouettes/*.jpg"
  specimen_pattern: "Sample_(\\d+)"      # which drops are one specimen
  camera: {height: 0.70, focal: 538.0, size: 256}
  fit:
    modes: [geometry, silhouette]        # geometry + (u,v); silhouette alone (rotation ψ fitted)
    free: [k_bend]                       # stretch and shear held at start, with their prior below
    start: {k_bend: 3.0e-6, k_shear: 10.0, k_stretch: 100.0}
    prior_sd_log10: {k_bend: 3.0, k_shear: 1.0, k_stretch: 1.0}
    sigma_geometry: 0.008                # m: the drops' own spread (dataset README)
    sigma_silhouette: 1.5                # px
    max_iterations: 6
  output: results/cusick/fabric-1
