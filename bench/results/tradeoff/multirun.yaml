hydra:
  run:
    dir: outputs/${now:%Y-%m-%d}/${now:%H-%M-%S.%f}_${hydra.job.override_dirname}
  sweep:
    dir: /work/sweep-tradeoff2
    subdir: ${hydra.job.num}_${hydra.job.override_dirname}
  launcher:
    _target_: hydra._internal.core_plugins.basic_launcher.BasicLauncher
  sweeper:
    _target_: hydra._internal.core_plugins.basic_sweeper.BasicSweeper
    max_batch_size: null
    params:
      +tradeoff: glob(*)
  help:
    app_name: roundtable
    header: "Roundtable: expression-driven NeRF head avatars for VR video conferencing.\n\
      \nUsage: python -m framework.run [task=<task>] [group=option ...] [key=value\
      \ ...]\n       python -m framework.run -m encoder=fourier,hash task=<task> \
      \    (a sweep)\n"
    footer: 'Groups named after a registry kind (encoder, deformer, sampler, field,
      pose, task) choose

      a registered component; schema/<kind> lists every registered schema of that
      kind (the

      typed configs the options build on). Slots take a kind twice, e.g.

      encoder@field.dir_encoder=fourier. Third-party plugins add options here once
      installed.

      --cfg job prints the composed config; --hydra-help shows Hydra''s own flags.

      '
    template: '${hydra.help.header}

      == Configuration groups ==

      $APP_CONFIG_GROUPS


      == Config (defaults) ==

      $CONFIG


      ${hydra.help.footer}

      '
  hydra_help:
    template: 'Hydra (${hydra.runtime.version})

      See https://hydra.cc for more info.


      == Flags ==

      $FLAGS_HELP


      == Configuration groups ==

      Compose your configuration from those groups (For example, append hydra/job_logging=disabled
      to command line)


      $HYDRA_CONFIG_GROUPS


      Use ''--cfg hydra'' to Show the Hydra config.

      '
    hydra_help: ???
  hydra_logging:
    version: 1
    formatters:
      simple:
        format: '[%(asctime)s][HYDRA] %(message)s'
    handlers:
      console:
        class: logging.StreamHandler
        formatter: simple
        stream: ext://sys.stdout
    root:
      level: INFO
      handlers:
      - console
    loggers:
      logging_example:
        level: DEBUG
    disable_existing_loggers: false
  job_logging:
    version: 1
    formatters:
      simple:
        format: '[%(asctime)s][%(name)s][%(levelname)s] - %(message)s'
    handlers:
      console:
        class: logging.StreamHandler
        formatter: simple
        stream: ext://sys.stdout
      file:
        class: logging.FileHandler
        formatter: simple
        filename: ${hydra.runtime.output_dir}/${hydra.job.name}.log
    root:
      level: INFO
      handlers:
      - console
      - file
    disable_existing_loggers: false
  env: {}
  mode: MULTIRUN
  searchpath: []
  callbacks:
    report:
      _target_: framework.tasks.report.ReportCallback
      retime_rounds: 3
  output_subdir: .hydra
  overrides:
    hydra:
    - hydra.sweep.dir=/work/sweep-tradeoff2
    - hydra.mode=MULTIRUN
    task:
    - +experiment=tradeoff
  job:
    name: run
    chdir: null
    override_dirname: +experiment=tradeoff
    id: ???
    num: ???
    config_name: config
    env_set: {}
    env_copy: []
    config:
      override_dirname:
        kv_sep: '='
        item_sep: ','
        exclude_keys:
        - task
        - sweep_dir
        - data.source
        - data.dataset_dir
        - data.cache_dir
        - train.dataset
        - train.checkpoint
        - evaluate.checkpoint
        - evaluate.dataset
        - render.checkpoint
        - stream.checkpoint
        - stream.source
        - export.checkpoint
        - bake.checkpoint
        - bench.checkpoint
        - bench.dataset
  runtime:
    version: 1.3.8
    version_base: '1.3'
    cwd: /work/main
    config_sources:
    - path: hydra.conf
      schema: pkg
      provider: hydra
    - path: conf
      schema: pkg
      provider: main
    - path: ''
      schema: structured
      provider: schema
    output_dir: ???
    choices:
      experiment: tradeoff
      preset: fast
      task: main
      data: synthetic
      pose: threedmm
      field: nerf
      encoder@field.code_encoder: identity
      encoder@field.dir_encoder: sh
      sampler: occupancy
      deformer: dq_grid
      encoder@deformer.code_encoder: identity
      encoder@deformer.pos_encoder: fourier
      encoder: hash
      hydra/env: default
      hydra/callbacks: null
      hydra/job_logging: default
      hydra/hydra_logging: default
      hydra/hydra_help: default
      hydra/help: default
      hydra/sweeper: basic
      hydra/launcher: basic
      hydra/output: default
  verbose: false
seed: 0
device: auto
objectives: []
task:
  name: main
data:
  name: synthetic
  image_size: 48
  val_fraction: 0.15
  dataset_dir: null
  cache_dir: ${hydra:sweep.dir}/datasets
  num_frames: 120
  width: 320
  height: 240
  fps: 30.0
  fov: 55.0
  distance: 0.5
  seed: 0
  yaw_range: 40.0
  pitch_range: 20.0
  roll_range: 5.0
  translation_range: 0.03
  landmark_noise_px: 0.0
  background:
  - 0.35
  - 0.42
  - 0.48
  seats: 6
  seat_radius: 0.6
  seat_fov: 25.0
encoder:
  name: hash
  num_levels: 8
  features_per_level: 2
  log2_table_size: 16
  base_resolution: 16
  max_resolution: 512
  outside: clamp
  chunk_size: 262144
  compile: false
deformer:
  name: dq_grid
  pos_encoder:
    name: fourier
    num_frequencies: 6
    include_input: true
    input_scale: 1.0
    anneal_steps: 0
  code_encoder:
    name: identity
    scale: 1.0
  width: 64
  depth: 2
  magnitude_weight: 0.001
  magnitude_norm: l2
  divergence_weight: 0.0
  divergence_samples: 1024
  resolution: 16
  k: 8
  neighbourhood: 2
  radius: 0.5
  activation_margin: 1
  rotation: axis_angle
  region: null
sampler:
  name: occupancy
  resolution: 64
  num_steps: 256
  cone_angle: 0.0
  update_every: 16
  warmup_steps: 64
  decay: 0.95
  threshold: 0.01
  update_fraction: 0.25
  early_stop_eps: 0.0001
  stratified: true
  chunk_size: 262144
field:
  name: nerf
  hidden_dim: 64
  num_layers: 2
  geo_feat_dim: 15
  color_hidden_dim: 64
  color_num_layers: 2
  density_activation: trunc_exp
  density_code: false
  color_code: true
  dir_encoder:
    name: sh
    degree: 4
  code_encoder:
    name: identity
    scale: 1.0
pose:
  name: threedmm
  fov_deg: 60.0
  intrinsics: null
  face_model: null
  expression_ridge: 0.1
  max_components: 16
  explained_variance: 0.999
  huber_px: 2.0
  expression_prior: 0.01
  identity_prior: 0.1
  smooth_pose: 1.0
  smooth_expression: 0.01
  iterations: 60
train:
  dataset: null
  checkpoint: null
  resume: false
  steps: 200
  max_seconds: 0.0
  batch_rays: 512
  foreground_fraction: 0.75
  frames_per_batch: 8
  lr: 0.01
  lr_final_ratio: 0.1
  mask_weight: 0.1
  background:
  - 0.0
  - 0.0
  - 0.0
  occupancy_codes: 4
  val_every: 200
  checkpoint_every: 200
  log_every: 10
  chunk: 16384
evaluate:
  checkpoint: null
  dataset: null
  max_frames: 3
  max_novel_views: 5
  chunk: 16384
render:
  checkpoint: null
  seats: 6
  table_radius: 0.6
  seat_height: 0.0
  fov: 30.0
  size: 64
  turntable_frames: 12
  turntable_degrees: 60.0
  fps: 12.0
  camera_path: null
  expression_frame: 0
  expression_file: null
  interpolate_frames: []
  chunk: 16384
stream:
  checkpoint: null
  source: null
  landmark_model: ${oc.env:ROUNDTABLE_FACE_LANDMARKER,../shared/data/face_landmarker.task}
  min_detection_confidence: 0.5
  min_presence_confidence: 0.5
  max_frames: null
  stride: 1
  size: 96
  views: []
  own_view: false
  head_motion: true
  realtime: true
  drop_late: true
  window: false
  write_video: true
  chunk: 16384
export:
  checkpoint: null
  output: null
  verify_samples: 65536
  tolerance: 0.001
bake:
  checkpoint: null
  output: null
  resolution: 128
  dilation: 1
  min_thickness: 0.001
  steps: 200
  batch_rays: 2048
  frames_per_batch: 4
  lr: 0.01
  mask_weight: 0.1
backend: torch
onnx_model: null
bench:
  checkpoint: null
  dataset: null
  aabb:
  - -0.1
  - -0.135
  - -0.125
  - 0.1
  - 0.23
  - 0.115
  code_dim: 4
  frames: 8
  warmup: 1
  size: 0
  overhead_rounds: 5
  pose: false
  chunk: 16384
sweep_dir: null
