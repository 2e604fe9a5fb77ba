# Every dataset the pipeline reads or writes, declared once.
# The catalog refuses to write a dataset or a column that is not declared here.
#
# kind: table  -> a Delta Lake table under <root>/tables/<name>; one atomic commit per write
# kind: files  -> content-addressed files under <root>/files/<name>/<aa>/<digest>.<ext>
# column types: string, bool, int32, int64, float32, float64, list<T>
# file: catalog|augmented -> the column names a file, relative to the catalog root or to <root>/augmented/;
#   digest: the column holding its sha256, or "name" when the file's stem is its digest (clap doctor checks both)
# pending: true (files) -> work a later run finishes, named by no commit yet; clap doctor never calls them orphans
version: 1
datasets:
  frames:
    kind: table
    description: One row per NAVSIM frame whose pose is usable, with its assigned roadblock and camera paths.
    producer: flows.ingest.ingest_flow / tasks.ingest.commit
    partition_by: [split]
    columns:
      - {name: token, type: string, nullable: false, doc: "frame token (16 hex)"}
      - {name: log_name, type: string, nullable: false}
      - {name: split, type: string, nullable: false}
      - {name: source, type: string, nullable: false, doc: "log pickle path relative to the NAVSIM root"}
      - {name: scene_token, type: string, nullable: false}
      - {name: frame_idx, type: int64, nullable: false, doc: "index within the nuPlan scene"}
      - {name: timestamp_us, type: int64, nullable: false}
      - {name: x, type: float64, nullable: false, doc: "global x, metres"}
      - {name: y, type: float64, nullable: false, doc: "global y, metres"}
      - {name: heading, type: float64, nullable: false, doc: "global yaw, rad, from the (w,x,y,z) quaternion"}
      - {name: vx, type: float64, nullable: false, doc: "ego frame, m/s"}
      - {name: vy, type: float64, nullable: false}
      - {name: ax, type: float64, nullable: false, doc: "ego frame, m/s^2"}
      - {name: ay, type: float64, nullable: false}
      - {name: speed, type: float64, nullable: false, doc: "hypot(vx, vy)"}
      - {name: heading_change, type: float64, nullable: true, doc: "wrapped yaw change since the previous frame; null at the start of a contiguous run"}
      - {name: driving_command, type: int32, nullable: false, doc: "0 left, 1 straight, 2 right, 3 unknown"}
      - {name: roadblock_ids, type: "list<string>", nullable: false, doc: "the nuPlan scene's route"}
      - {name: roadblock_id, type: string, nullable: true, doc: "assigned by the roadblock strategy; null when none applies"}
      - {name: map_location, type: string, nullable: false}
      - {name: sensor_root, type: string, nullable: false, doc: "absolute sensor_blobs/<split> directory the camera paths are relative to"}
      - {name: cam_f0, type: string, nullable: false, doc: "CAM_F0 data_path, relative to sensor_root"}
      - {name: cam_l0, type: string, nullable: false}
      - {name: cam_l1, type: string, nullable: false}
      - {name: cam_l2, type: string, nullable: false}
      - {name: cam_r0, type: string, nullable: false}
      - {name: cam_r1, type: string, nullable: false}
      - {name: cam_r2, type: string, nullable: false}
      - {name: cam_b0, type: string, nullable: false}
      - {name: lidar_path, type: string, nullable: true}
      - {name: missing_cameras, type: "list<string>", nullable: false, doc: "cameras whose image file does not exist"}
      - {name: run_index, type: int32, nullable: false, doc: "index of the gap-free run within the log"}
      - {name: is_sample, type: bool, nullable: false, doc: "3 earlier and 8 later frames without a gap, and every camera present"}

  samples:
    kind: table
    description: Planner samples, one per frame with a full gap-free window; trajectories in the current ego frame.
    producer: flows.ingest.ingest_flow / tasks.ingest.commit
    partition_by: [split]
    columns:
      - {name: token, type: string, nullable: false}
      - {name: log_name, type: string, nullable: false}
      - {name: split, type: string, nullable: false}
      - {name: route_id, type: string, nullable: true, doc: "null when the frame has no roadblock"}
      - {name: roadblock_id, type: string, nullable: true}
      - {name: timestamp_us, type: int64, nullable: false}
      - {name: history, type: "list<list<float64>>", nullable: false, doc: "(4, 3) x, y, heading of frames c-3..c relative to c; last row zeros"}
      - {name: future, type: "list<list<float64>>", nullable: false, doc: "(8, 3) x, y, heading of frames c+1..c+8 relative to c (0.5..4.0 s)"}

  routes:
    kind: table
    description: Contiguous traversals of one roadblock in one log, cut into pieces of at most 14 frames.
    producer: flows.ingest.ingest_flow / tasks.ingest.commit
    partition_by: [split]
    columns:
      - {name: route_id, type: string, nullable: false, doc: "<log_name>:<first token>"}
      - {name: log_name, type: string, nullable: false}
      - {name: split, type: string, nullable: false}
      - {name: roadblock_id, type: string, nullable: false}
      - {name: tokens, type: "list<string>", nullable: false, doc: "frame tokens in time order"}
      - {name: start_us, type: int64, nullable: false}
      - {name: end_us, type: int64, nullable: false}
      - {name: n_frames, type: int32, nullable: false}

  annotations:
    kind: table
    description: The annotated boxes of each frame that carries them (NAVSIM's anns), in the frame's ego frame; a frame without anns has no row.
    producer: flows.ingest.ingest_flow / tasks.ingest.commit
    partition_by: [split]
    columns:
      - {name: token, type: string, nullable: false, doc: "frame token"}
      - {name: log_name, type: string, nullable: false}
      - {name: split, type: string, nullable: false}
      - {name: n_boxes, type: int32, nullable: false}
      - {name: n_dropped, type: int32, nullable: false, doc: "boxes of the frame quarantined (dropped_box): the scene is not whole when > 0"}
      - {name: names, type: "list<string>", nullable: false, doc: "NAVSIM class per box: vehicle, pedestrian, bicycle, traffic_cone, barrier, czone_sign, generic_object"}
      - {name: track_tokens, type: "list<string>", nullable: false, doc: "one per object for its whole life in the log"}
      - {name: instance_tokens, type: "list<string>", nullable: false, doc: "one per box"}
      - {name: boxes, type: "list<list<float64>>", nullable: false, doc: "(N, 7) x, y, z, length, width, height, yaw; ego frame, metres and rad"}
      - {name: velocities, type: "list<list<float64>>", nullable: false, doc: "(N, 3) the object's velocity in the ego frame, m/s"}

  quarantine:
    kind: table
    description: Input that a stage could not use, with the reason; every stage appends its own rows.
    producer: "every stage; ingestion: tasks.ingest.commit"
    partition_by: [stage, split]
    columns:
      - {name: stage, type: string, nullable: false, doc: "ingest, labeling, ..."}
      - {name: split, type: string, nullable: false}
      - {name: source, type: string, nullable: false, doc: "path relative to the NAVSIM root"}
      - {name: log_name, type: string, nullable: true}
      - {name: frame_index, type: int64, nullable: true, doc: "position of the frame in the log pickle"}
      - {name: token, type: string, nullable: true}
      - {name: action, type: string, nullable: false, doc: "dropped_file, dropped_frame, kept_pose_only, dropped_box or dropped_annotations"}
      - {name: reason, type: string, nullable: false, doc: "names the file, the frame and what was expected"}

  ingest_shards:
    kind: files
    description: Per-log staged Parquet shards of frames, samples, routes, annotations and quarantine, committed together by the ingest flow.
    producer: tasks.ingest.ingest_log

  planners:
    kind: table
    description: Frozen backbones, one row per trained weights file, with what rebuilds each (clap.planner.loading).
    producer: flows.planner.pretrain_flow / tasks.planner.pretrain; flows.planner.vlm_planner_flow / tasks.vlm.pretrain_vlm
    partition_by: []
    columns:
      - {name: backbone_hash, type: string, nullable: false, doc: "hash of every weight of the backbone (a VLM's and its decoder's)"}
      - {name: kind, type: string, nullable: false, doc: "reference, qwen2_5_vl or qwen3_vl"}
      - {name: name, type: string, nullable: false, doc: "reference, or the VLM's folder name"}
      - {name: config_json, type: string, nullable: false, doc: "the kind's config: the reference planner's, or a VLM's template, tokens, image sizes and decoder"}
      - {name: settings_json, type: string, nullable: false}
      - {name: weights_path, type: string, nullable: false, file: catalog, digest: weights_sha256, doc: "safetensors file, relative to the catalog root: the whole reference planner, or a VLM's trajectory decoder"}
      - {name: weights_sha256, type: string, nullable: false}
      - {name: model_dir, type: string, nullable: true, doc: "the local folder a VLM's frozen weights are read from; null for the reference planner"}
      - {name: n_parameters, type: int64, nullable: false}
      - {name: train_split, type: string, nullable: false}
      - {name: train_losses, type: "list<float64>", nullable: false}
      - {name: train_seconds, type: float64, nullable: false}
      - {name: trained_at, type: string, nullable: false, doc: "UTC, ISO 8601: the newest planner is the latest of these (a scan returns rows in no set order)"}

  planner_weights:
    kind: files
    description: Planner weights as safetensors (config and hash in the planners table).
    producer: tasks.planner.pretrain, tasks.vlm.pretrain_vlm

  predictions:
    kind: table
    description: Per-sample planner predictions with ADE@4s and FDE@4s against the human future.
    producer: tasks.frozen.predict
    partition_by: [split]
    columns:
      - {name: token, type: string, nullable: false}
      - {name: split, type: string, nullable: false}
      - {name: roadblock_id, type: string, nullable: true}
      - {name: backbone_hash, type: string, nullable: false}
      - {name: method, type: string, nullable: false, doc: "frozen, constant_velocity, ..."}
      - {name: seed, type: int64, nullable: false}
      - {name: trajectory, type: "list<list<float64>>", nullable: false, doc: "(8, 3) predicted x, y, heading"}
      - {name: ade, type: float64, nullable: false}
      - {name: fde, type: float64, nullable: false}

  planner_diagnostics:
    kind: table
    description: The frozen planner as a target for CLAP, on the test frames of the scenario roadblocks.
    producer: tasks.frozen.diagnose
    partition_by: []
    columns:
      - {name: backbone_hash, type: string, nullable: false}
      - {name: metrics_json, type: string, nullable: false, doc: "hard_ade, normal_ade, cv_normal_ade, probe_accuracy, finetune_hard_ade (null for a VLM), ..."}

  partition:
    kind: table
    description: Challenging / normal frames per roadblock with fine labels; from the oracle or the labeling pipeline.
    producer: tasks.train.build_partition (source oracle) or the labeling flow
    partition_by: [source]
    columns:
      - {name: token, type: string, nullable: false}
      - {name: roadblock_id, type: string, nullable: false}
      - {name: split, type: string, nullable: false}
      - {name: is_challenging, type: bool, nullable: false}
      - {name: fine_label, type: string, nullable: true, doc: "{long}__{lat}__{component}__{uncertainty}; null for normal frames"}
      - {name: source, type: string, nullable: false, doc: "oracle, or the labeling run that produced it"}

  label_requests:
    kind: table
    description: Each labeling of a route (appended; a route's newest row by recorded_at is its state); the cache that keeps a paid request from being sent twice.
    producer: tasks.labeling.commit_labels
    partition_by: [labeler]
    columns:
      - {name: route_id, type: string, nullable: false}
      - {name: roadblock_id, type: string, nullable: false}
      - {name: split, type: string, nullable: false}
      - {name: labeler, type: string, nullable: false, doc: "claude or kinematic: the partition source its labels become"}
      - {name: model, type: string, nullable: false, doc: "model id, or the offline rule's version"}
      - {name: instructions_hash, type: string, nullable: false, doc: "system text and taxonomy (clap.labeling.taxonomy.instructions_hash)"}
      - {name: request_key, type: string, nullable: false, doc: "frames, telemetry, map, prompt, taxonomy, model and request settings; equal keys are never sent twice"}
      - {name: outcome, type: string, nullable: false, doc: "labelled; flagged (invalid twice, see label_issues); refused (the API refused it: sent again next run, a refusal costs nothing); failed (a transient API failure: sent again next run); triaged (no frame above the route mean + delta: never sent)"}
      - {name: n_segments, type: int32, nullable: false}
      - {name: triage_delta, type: float64, nullable: true, doc: "triaged rows: the delta triage used (a partition with a smaller delta could keep what it skipped)"}
      - {name: backbone_hash, type: string, nullable: true, doc: "triaged rows: the planner whose ADE triage read"}
      - {name: recorded_at, type: string, nullable: false, doc: "UTC, ISO 8601"}

  segments:
    kind: table
    description: Route segments with a non-trivial driving decision, as a labeler proposed them (before empirical validation); appended, a route's current segments are those of its current request_key in label_requests.
    producer: tasks.labeling.commit_labels
    partition_by: [labeler]
    columns:
      - {name: route_id, type: string, nullable: false}
      - {name: roadblock_id, type: string, nullable: false}
      - {name: split, type: string, nullable: false}
      - {name: segment_index, type: int32, nullable: false, doc: "0.. in time order within the route"}
      - {name: start_frame, type: int32, nullable: false, doc: "index into the route's frames, inclusive"}
      - {name: end_frame, type: int32, nullable: false, doc: "inclusive"}
      - {name: start_token, type: string, nullable: false}
      - {name: end_token, type: string, nullable: false}
      - {name: longitudinal, type: string, nullable: false}
      - {name: lateral, type: string, nullable: false}
      - {name: component, type: string, nullable: false}
      - {name: uncertainty, type: string, nullable: false}
      - {name: reasoning, type: string, nullable: false}
      - {name: labeler, type: string, nullable: false}
      - {name: model, type: string, nullable: false}
      - {name: instructions_hash, type: string, nullable: false}
      - {name: request_key, type: string, nullable: false}

  label_issues:
    kind: table
    description: Routes a labeler could not label, with the reason; such a route gets no segments (never a silently wrong label). Appended, like segments.
    producer: tasks.labeling.commit_labels
    partition_by: [labeler]
    columns:
      - {name: route_id, type: string, nullable: false}
      - {name: roadblock_id, type: string, nullable: false}
      - {name: split, type: string, nullable: false}
      - {name: labeler, type: string, nullable: false}
      - {name: model, type: string, nullable: false}
      - {name: request_key, type: string, nullable: false}
      - {name: kind, type: string, nullable: false, doc: "invalid_output (invalid twice) or api_error (refused, or failing after every retry)"}
      - {name: transient, type: bool, nullable: false, doc: "an outage: the next run sends the route again"}
      - {name: reason, type: string, nullable: false}
      - {name: recorded_at, type: string, nullable: false}

  label_usage:
    kind: table
    description: Token usage and dollars of every labeling response, appended as responses arrive.
    producer: tasks.labeling.commit_labels
    partition_by: [labeler]
    columns:
      - {name: route_id, type: string, nullable: false}
      - {name: labeler, type: string, nullable: false}
      - {name: model, type: string, nullable: false}
      - {name: request_key, type: string, nullable: false}
      - {name: attempt, type: int32, nullable: false, doc: "0 the first answer, 1 the re-ask"}
      - {name: batch, type: bool, nullable: false, doc: "through the Message Batches API (half price)"}
      - {name: input_tokens, type: int64, nullable: false}
      - {name: output_tokens, type: int64, nullable: false}
      - {name: cache_creation_input_tokens, type: int64, nullable: false}
      - {name: cache_read_input_tokens, type: int64, nullable: false}
      - {name: dollars, type: float64, nullable: false}
      - {name: budget_key, type: string, nullable: true, doc: "the budget that paid for it: refresh:<run id> for a refresh and every rerun of it (its first run's id); null for a `clap label` run, whose --budget-usd is its own"}
      - {name: recorded_at, type: string, nullable: false, doc: "UTC, ISO 8601"}

  label_shards:
    kind: files
    description: One labeling chunk's outcomes (segments, issues, usage) as JSON, staged before they are committed to the labeling tables.
    producer: tasks.labeling.label_chunk

  label_journal:
    kind: files
    description: "Each answer of a sync labeling run as it arrives, one JSON file per answer at <answer id>.json under the labeler's folder (not content-addressed: a journal, discarded once the answer is committed); a run that dies before its chunk's commit leaves them for the next run to commit."
    producer: tasks.labeling.label_chunk (clap.labeling.journal)
    pending: true             # paid for and not yet committed: the next run commits them; never an orphan

  label_batches:
    kind: table
    description: Message Batches a batch labeling run meant to create, created and collected, so a run that died anywhere between create and commit resumes from its batch ids, or finds through the API the batch whose id it never recorded.
    producer: tasks.labeling (clap.labeling.batch_store.CatalogBatchStore)
    partition_by: []
    columns:
      - {name: run_key, type: string, nullable: false, doc: "hash of the run's request keys"}
      - {name: batch_id, type: string, nullable: true, doc: "submitted and collected rows"}
      - {name: state, type: string, nullable: false, doc: "intent (recorded before the create is sent), then submitted (the create returned this batch id, or a rerun adopted the batch it made) or void (it made no batch); collected once the batch's answers are committed"}
      - {name: intent_id, type: string, nullable: true, doc: "intent rows, and the submitted or void row that resolves one"}
      - {name: n_requests, type: int64, nullable: false}
      - {name: custom_ids, type: "list<string>", nullable: true, doc: "intent rows: the batch's requests"}
      - {name: route_ids, type: "list<string>", nullable: true, doc: "intent and submitted rows: the run's routes, so a later run can finish it"}
      - {name: budget_key, type: string, nullable: true, doc: "the budget its answers are charged to (label_usage.budget_key)"}
      - {name: recorded_at, type: string, nullable: false, doc: "UTC, ISO 8601; an intent's is its time"}

  augmented_frames:
    kind: table
    description: One row per frame and condition an editor was given, kept or rejected by the geometry gate. Every field of the source frame and sample is inherited; a kept row's camera paths point at the edited images, which mirror the NAVSIM sensor layout under <catalog>/augmented/<edit_root>/.
    producer: tasks.augment.commit_augmented (clap.augment.store)
    partition_by: [editor, split, condition]
    columns:
      - {name: token, type: string, nullable: false, doc: "the source frame's token"}
      - {name: log_name, type: string, nullable: false}
      - {name: split, type: string, nullable: false}
      - {name: scene_token, type: string, nullable: false}
      - {name: timestamp_us, type: int64, nullable: false}
      - {name: x, type: float64, nullable: false}
      - {name: y, type: float64, nullable: false}
      - {name: heading, type: float64, nullable: false}
      - {name: vx, type: float64, nullable: false}
      - {name: vy, type: float64, nullable: false}
      - {name: ax, type: float64, nullable: false}
      - {name: ay, type: float64, nullable: false}
      - {name: driving_command, type: int32, nullable: false}
      - {name: roadblock_id, type: string, nullable: true}
      - {name: route_id, type: string, nullable: true}
      - {name: history, type: "list<list<float64>>", nullable: false, doc: "the sample's (4, 3) history, as in samples"}
      - {name: future, type: "list<list<float64>>", nullable: false, doc: "the sample's (8, 3) future, as in samples"}
      - {name: partition_source, type: string, nullable: true, doc: "the partition the label columns come from; null when the frame has no partition row"}
      - {name: is_challenging, type: bool, nullable: true}
      - {name: fine_label, type: string, nullable: true}
      - {name: condition, type: string, nullable: false, doc: "rain or dusk"}
      - {name: preset_json, type: string, nullable: false, doc: "the condition's parameters and seed, shared by the timestamp's four cameras"}
      - {name: attempt, type: int32, nullable: false, doc: "0 the first edit; 1.. a retry with another preset after a failed gate"}
      - {name: editor, type: string, nullable: false, doc: "classical, qwen (or a test's fake)"}
      - {name: model, type: string, nullable: false, doc: "the weights' digest, or the classical algorithm's version"}
      - {name: editor_fingerprint, type: string, nullable: false, doc: "settings, model and (for an instruction-following editor) the prompt file's digest"}
      - {name: instructions_hash, type: string, nullable: true, doc: "prompts/augment.yaml's digest when the editor reads it"}
      - {name: seed, type: int64, nullable: false, doc: "the augmentation run's seed the presets are drawn from"}
      - {name: edit_key, type: string, nullable: false, doc: "source pixels, condition, seed, editor fingerprint and gate settings: equal keys are never edited twice"}
      - {name: status, type: string, nullable: false, doc: "kept (passed the gate) or rejected (failed it on every attempt; never enters a training set)"}
      - {name: corner_shift_px, type: float64, nullable: true, doc: "the gate's worst camera: largest corner displacement of the fitted similarity, source pixels"}
      - {name: min_tile_edge_recall, type: float64, nullable: true, doc: "the gate's worst camera and tile: share of source edges found in the edit"}
      - {name: gate_reason, type: string, nullable: false, doc: "empty when kept; else why the last attempt failed"}
      - {name: edit_root, type: string, nullable: false, doc: "the folder under <catalog>/augmented/ this editor configuration writes to"}
      - {name: cam_f0, type: string, nullable: true, file: augmented, digest: cam_f0_sha256, doc: "edited CAM_F0 relative to <catalog>/augmented/: <edit_root>/<split>/<log>/CAM_F0/<stem>_<condition>.jpg; for a rejected row the last attempt under <edit_root>/rejected/"}
      - {name: cam_l0, type: string, nullable: true, file: augmented, digest: cam_l0_sha256}
      - {name: cam_r0, type: string, nullable: true, file: augmented, digest: cam_r0_sha256}
      - {name: cam_b0, type: string, nullable: true, file: augmented, digest: cam_b0_sha256}
      - {name: cam_f0_sha256, type: string, nullable: true, doc: "sha256 of the edited CAM_F0 file's bytes"}
      - {name: cam_l0_sha256, type: string, nullable: true}
      - {name: cam_r0_sha256, type: string, nullable: true}
      - {name: cam_b0_sha256, type: string, nullable: true}
      - {name: source_cam_f0, type: string, nullable: false, doc: "the original's data_path, relative to the frame's sensor_root"}
      - {name: source_cam_l0, type: string, nullable: false}
      - {name: source_cam_r0, type: string, nullable: false}
      - {name: source_cam_b0, type: string, nullable: false}
      - {name: edit_seconds, type: float64, nullable: false, doc: "the editor's time for this timestamp's cameras (all attempts); 0 when cached"}

  augment_shards:
    kind: files
    description: One augmentation task's rows (a roadblock x split x condition) as Parquet, staged before the single augmented_frames commit.
    producer: tasks.augment.augment_roadblock

  partition_decisions:
    kind: table
    description: Why each frame a labeler proposed as challenging is or is not challenging in the partition (one row per frame and step that decided).
    producer: tasks.partition.build_label_partition
    partition_by: [source]
    columns:
      - {name: token, type: string, nullable: false}
      - {name: roadblock_id, type: string, nullable: false}
      - {name: split, type: string, nullable: false}
      - {name: route_id, type: string, nullable: false}
      - {name: source, type: string, nullable: false}
      - {name: step, type: string, nullable: false, doc: "validation, coherence or kept"}
      - {name: reason, type: string, nullable: false}

  validation_split:
    kind: table
    description: The trainval pool of each roadblock split once into train and validation (one traversal held out), for every method.
    producer: tasks.train.build_validation_split
    partition_by: []
    columns:
      - {name: token, type: string, nullable: false}
      - {name: roadblock_id, type: string, nullable: false}
      - {name: role, type: string, nullable: false, doc: "train or val"}

  prompts:
    kind: table
    description: One trained prompt set per scope (roadblock or merged), method, seed and protocol (the deployable artefact and its metadata).
    producer: tasks.train.commit (clap.jobs.commit_runs.commit_runs)
    partition_by: [protocol, method, partition_source]
    columns:
      - {name: roadblock_id, type: string, nullable: false, doc: "the roadblock, or __merged__ for one prompt over every roadblock"}
      - {name: method, type: string, nullable: false}
      - {name: seed, type: int64, nullable: false}
      - {name: protocol, type: string, nullable: false, doc: "test (trained on trainval, evaluated on test) or validation (trained on the validation split's train role, evaluated on its held-out traversal)"}
      - {name: m, type: int64, nullable: false}
      - {name: n, type: int64, nullable: false}
      - {name: layer, type: int64, nullable: false}
      - {name: readout, type: string, nullable: false, doc: "suffix: mean over the rows after P_B (and what stage 1 read, when not the same)"}
      - {name: backbone_hash, type: string, nullable: false}
      - {name: partition_version, type: int64, nullable: false}
      - {name: partition_source, type: string, nullable: false, doc: "the partition source the prompts trained on: oracle, kinematic, claude"}
      - {name: settings_hash, type: string, nullable: false}
      - {name: settings_json, type: string, nullable: false}
      - {name: n_train_frames, type: int64, nullable: false}
      - {name: train_losses_json, type: string, nullable: false}
      - {name: train_seconds, type: float64, nullable: false}
      - {name: path, type: string, nullable: false, file: catalog, digest: name, doc: "safetensors (the prompts, d_star, gate, mixture), relative to the catalog root"}

  prompt_weights:
    kind: files
    description: Prompt tensors per roadblock as safetensors (P_A, P_B and d* when present).
    producer: tasks.train.train_and_evaluate

  evaluation:
    kind: table
    description: ADE@4s / FDE@4s and safety sub-scores per method, roadblock, frame subset and seed on held-out frames (prompts never see them).
    producer: tasks.train.commit (clap.jobs.commit_runs.commit_runs)
    partition_by: [split, method, partition_source, eval_partition_source]
    columns:
      - {name: method, type: string, nullable: false}
      - {name: roadblock_id, type: string, nullable: false}
      - {name: scope, type: string, nullable: false, doc: "the roadblock the prompts were trained on, or __merged__"}
      - {name: subset, type: string, nullable: false, doc: "hard, normal, normal_before, normal_after, normal_during, normal_no_event; with a per-frame rule also hard_gated_on, normal_gated_on (frames given the prompts)"}
      - {name: seed, type: int64, nullable: false}
      - {name: split, type: string, nullable: false, doc: "test, or val (the held-out traversal of trainval)"}
      - {name: ade, type: float64, nullable: false, doc: "mean over the subset's frames, metres"}
      - {name: fde, type: float64, nullable: false}
      - {name: n_frames, type: int64, nullable: false}
      - {name: backbone_hash, type: string, nullable: false}
      - {name: partition_version, type: int64, nullable: false}
      - {name: partition_source, type: string, nullable: false, doc: "the partition source the prompts trained on"}
      - {name: eval_partition_source, type: string, nullable: false, doc: "the partition source whose held-out labels define the subsets"}
      - {name: view, type: string, nullable: false, doc: "the pixels the held-out frames were seen in: clear, <condition>/edited (an editor's kept edits), <condition>/world (the world's own renders)"}
      - {name: prompts_path, type: string, nullable: true, file: catalog, digest: name, doc: "null for methods without trained prompts (frozen, notice)"}
      - {name: n_scored, type: int64, nullable: false, doc: "frames of the subset whose whole 4 s scene is annotated: the safety columns are means over these (clap.evaluate.frame_safety)"}
      - {name: collision_rate, type: float64, nullable: true, doc: "share of the scored frames whose plan collides at fault (NAVSIM's rules, docs/evaluation.md); null when none was scored"}
      - {name: nc, type: float64, nullable: true, doc: "mean no-at-fault-collision sub-score: 1, 0.5 for a static object, 0 for an agent"}
      - {name: dac, type: float64, nullable: true, doc: "mean drivable-area compliance; null without a drivable-area map"}
      - {name: ep, type: float64, nullable: true, doc: "mean ego progress along the ground truth's path"}
      - {name: ttc, type: float64, nullable: true, doc: "mean time-to-collision sub-score (1: never within 1 s of a collision in front)"}
      - {name: comfort, type: float64, nullable: true, doc: "share of plans within NAVSIM's comfort bounds, at 2 Hz"}
      - {name: pdm, type: float64, nullable: true, doc: "mean composite nc x dac x (5 ep + 5 ttc + 2 comfort) / 12; null without a drivable-area map"}

  prompt_registry:
    kind: table
    description: Every promotion decision and rollback of a roadblock's prompt pair, appended in order; replaying them gives the pair each roadblock and backbone uses now (clap prompts current).
    producer: tasks.promote (clap.promote.registry.record)
    partition_by: []
    columns:
      - {name: sequence, type: int64, nullable: false, doc: "order of the decisions, over the whole table"}
      - {name: decided_at, type: string, nullable: false, doc: "UTC, ISO 8601"}
      - {name: roadblock_id, type: string, nullable: false}
      - {name: backbone_hash, type: string, nullable: false}
      - {name: action, type: string, nullable: false, doc: "promote or rollback"}
      - {name: outcome, type: string, nullable: false, doc: "promoted (the candidate is now current), kept (the current pair stays), rolled_back (back to the pair before)"}
      - {name: reason, type: string, nullable: false, doc: "the rule's verdict in words, with its numbers"}
      - {name: candidate_path, type: string, nullable: true, file: catalog, digest: name, doc: "the pair judged (promote) or put back (rollback): current after the row unless it was kept; null: the frozen planner"}
      - {name: candidate_method, type: string, nullable: false}
      - {name: candidate_seed, type: int64, nullable: true}
      - {name: candidate_layer, type: int64, nullable: true}
      - {name: incumbent_path, type: string, nullable: true, file: catalog, digest: name, doc: "the pair current before this decision; null: the frozen planner"}
      - {name: incumbent_method, type: string, nullable: false}
      - {name: incumbent_seed, type: int64, nullable: true}
      - {name: incumbent_layer, type: int64, nullable: true}
      - {name: protocol, type: string, nullable: true, doc: "the candidate's protocol, whose held-out frames judged it (null for a rollback)"}
      - {name: split, type: string, nullable: true, doc: "the split of those held-out frames: test, or val (the held-out traversal)"}
      - {name: partition_version, type: int64, nullable: true}
      - {name: partition_source, type: string, nullable: true}
      - {name: candidate_hard_ade, type: float64, nullable: true}
      - {name: incumbent_hard_ade, type: float64, nullable: true}
      - {name: candidate_normal_ade, type: float64, nullable: true}
      - {name: incumbent_normal_ade, type: float64, nullable: true}
      - {name: n_hard, type: int64, nullable: true}
      - {name: n_normal, type: int64, nullable: true}
      - {name: min_gain, type: float64, nullable: true}
      - {name: normal_tolerance, type: float64, nullable: true}

  catalog_lease:
    kind: table
    description: The lease of a catalog on an object store (clap.lease), as a log of events; replayed in commit order, the first live acquire holds it, so of two refreshes started together one refuses. A local catalog uses a file lock instead.
    producer: clap.lease
    partition_by: []
    columns:
      - {name: lease_id, type: string, nullable: false}
      - {name: event, type: string, nullable: false, doc: "acquire, renew or release"}
      - {name: holder_json, type: string, nullable: false, doc: "what holds it: the run, pid, host, since"}
      - {name: at, type: string, nullable: false, doc: "UTC, ISO 8601, by the writer's clock"}
      - {name: expires_at, type: string, nullable: false, doc: "an acquire or renew: the lease ends then unless renewed"}
      - {name: breaks, type: string, nullable: true, doc: "an acquire that takes over a lease whose holder is gone: that lease's id"}
