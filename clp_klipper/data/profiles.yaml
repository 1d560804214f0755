# Named controller profiles, one per filament (Policy.from_profile(name, overrides)).
# Any Policy option may appear (docs/control.md lists them with defaults and limits);
# `detect:` holds detection settings (the vision core's DetectSettings fields).
# A user's own file with the same shape: `clp simulate --profile NAME --profiles FILE`,
# Policy.from_profile(name, path=FILE).
profiles:
  paper:
    # The paper's setup: Filaflex 60A, light filament, dark enclosure, fixed binary threshold,
    # one ironing pass, no escalation.
    threshold: 3
    flow: 0.2
    speed: 0.6
    max_passes: 1
    escalation: continue
    correction: whole      # the paper's whole-layer ironing (its per-defect repair failed on calibration error)
    detect:
      mode: fixed          # one gray level for every layer, as the paper did
      threshold: 90
  filaflex60a:
    # Very soft TPU: random under-extrusion is common; re-inspect once more, tell the user.
    threshold: 3
    flow: 0.2
    speed: 0.6
    max_passes: 2
    escalation: notify
    detect:
      mode: auto
  tpu95a:
    # Stiffer TPU prints more reliably: a higher tally before ironing, faster ironing.
    threshold: 4
    flow: 0.15
    speed: 0.7
    max_passes: 2
    escalation: notify
    detect:
      mode: auto
  dark-tpu:
    # Dark or transparent filament: little contrast between a hole and the wall;
    # adaptive thresholding, stricter size limits, never pause on a doubtful tally.
    threshold: 4
    flow: 0.2
    speed: 0.6
    max_passes: 1
    escalation: notify
    detect:
      mode: auto
      auto_contrast: 0.15  # a hole is only ~15-25 % darker than dark filament
      min_defect_mm: 0.3
