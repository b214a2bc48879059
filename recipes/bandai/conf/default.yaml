# Bandai-Namco hand gestures. Key prefixes name the stage that first reads them (see
# recipes/shake/conf/default.yaml and docs/recipes.md). run.sh sets region (hands) and the
# retrieved labels (gesture: wave_both wave_left wave_right bye byebye guide, the builder's labels
# of the target contents below).

# stage 0: local/prepare.py → torchgesture.datasets.bandai.build_bandai_corpus (see their docstrings)
corpus_seed: 0
corpus_targets: [wave-both-hands, wave-left-hand, wave-right-hand, bye, byebye, guide]  # clip contents
corpus_distractors: all           # distractor contents (walk, run, bow, respond, call, ...), or a list
corpus_examples_per_target: 6     # clips per target joined into the examples session, not in any stream
corpus_max_takes_per_target: 0    # stream clips per target (0 = every other clip)
corpus_max_distractor_takes: 0    # distractor clips in all (0 = every one)
corpus_tune_streams: 3            # fully annotated streams the threshold is cross-validated on
corpus_search_streams: 3
corpus_blend_s: 0.5               # interpolation between consecutive clips
corpus_speech: false              # no speech: stages 6, 7, 9, 10 are skipped

# stages 1-4: retrieval (the paper's settings; torchgesture retrieve fixes the reduce_, segment_
# and prefilter_ keys at these values)
reduce_codes: 32
reduce_max_gap: 5
reduce_detrend: none
segment_start_step: 5
segment_scales: 30
prefilter_nu: 0.05
prefilter_target_accuracy: 0.85
retrieval_sigma: median           # a number (the paper's 0.1) or a rule: median, zhou, mean, nn
retrieval_contrast: true          # the targets contrast with each other: bye (right hand) vs wave_right, ...
retrieval_warp_weight: 0          # DTAK weight of the warping steps: 0 (retrieve's default) .. 1 (Zhou's DTAK)
retrieval_velocity: false         # append the angles' velocities as features (the head recipes do)
retrieval_features: angles        # angles | kinematic: elbow/wrist positions and hand backs (hands), forward/up (head);
                                  # kinematic helped the learned retriever on real arm gestures (docs/learned-retrieval.md)
retrieval_dim_weights: none       # none | consistency: weigh the DTAK kernel's dimensions by their
                                  # consistency in the examples (retrieve --dim-weights; docs/retrieval.md)
retrieval_cohort: 0               # windows of the streams for cohort normalisation (retrieve --cohort;
                                  # docs/retrieval.md); 0 = off, so the recorded RESULTS.md stay what they are
threshold: cv
threshold_folds: 3

# stage 8: previews of the best detections
render_size: 640x480
render_fps: 30
render_examples: 3
render_pad: 0.5

# stage 11: learned retrieval (a frame encoder trained through soft DTAK, docs/learned-retrieval.md);
# stage 10 (the GRU generator) needs speech and is skipped
encoder_steps: 60             # training steps (60 beat 300 on these streams there)
encoder_dim: 12               # embedding dimension
encoder_sigma: 0.5            # DTAK kernel width on the unit-sphere embeddings
encoder_gamma: 0.05           # soft-DTAK smoothing
encoder_temperature: 0.05     # InfoNCE temperature
encoder_seed: 0
encoder_count: 2              # encoders trained and averaged (learned_retriever's default)
encoder_raw_weight: 0.5       # the raw-angle DTAK's share of the learned retriever's score
encoder_contrast: false       # contrast in the learned retriever's decision (off: it lowered the F there)
