# The ablation of the cart-pole's default recipe (docs/ablation.md): each variant switches one
# addition to the published method off, `paper` runs the algorithm as published.
#   safetraj sweep --task cartpole --safety rejection --seeds 0-4 \
#       --variants examples/ablation.yaml --output-dir runs/ablation --no-video
default: {}
paper: {recipe: paper}
no-goal-feedback: {goal-feedback: false}
no-selection: {select-interval: 0}
no-width-schedule: {reward-width-steps: 0}
no-undo: {min-kept-fraction: 0}
full-undo: {undo-fraction: 1}
no-fallback: {fallback: false}
no-gp-restart: {gp-restart: false}
no-fixed-samples: {fixed-samples: false}
paths-128: {num-paths: 128}
paper-policy:
  num-centers: 30
  policy-lengthscale: 1.0
  init-weight-std: 0.1
  center-spread: initial
  fan-in-scaling: false
paper-optimiser: {lr: 0.01, lr-decay: 0.01, policy-steps: 500}
no-lengthscale-floor: {gp-min-lengthscale: 0}
exact-gp: {num-inducing: 0}
