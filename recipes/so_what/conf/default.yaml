# Recipe so_what: the so-what gesture (palms turned up and out) (hands) on the synthetic corpus.
# Each key's prefix names the stage that first reads it (corpus 0, reduce 1, segment and
# prefilter 2, retrieval and threshold 3, evaluate 5, dbn 6, synth 7, render 8, analyze 9,
# gru 10, encoder 11):
# changing a key reruns that stage and the ones after it. run.sh sets gesture and region.
# Override any key on the command line: ./run.sh --retrieval-sigma 0.2. See docs/recipes.md.

# stage 0: torchgesture make-corpus
corpus_minutes: 10            # total length (sessions of ~corpus_session_minutes)
corpus_seed: 0
corpus_session_minutes: 1.5
corpus_examples_per_gesture: 8  # example clips of each gesture in examples.csv
corpus_speech: true           # the corpus has speech: run stages 6-9

# stages 1-4: retrieval (the paper's settings; torchgesture retrieve fixes the reduce_, segment_
# and prefilter_ keys at these values)
reduce_codes: 32              # LBG-VQ codewords
reduce_max_gap: 5             # longest run of one codeword collapsed into one frame
reduce_detrend: none          # seconds of moving average removed from the angles first (none: off)
segment_start_step: 5         # segments start every 5 reduced frames
segment_scales: 30            # 31 lengths from 0.9 x shortest to 1.3 x longest example
prefilter_nu: 0.05            # one-class SVM nu
prefilter_target_accuracy: 0.85
retrieval_sigma: median       # DTAK kernel width: a number (the paper's 0.1) or a rule from the
                              # examples (median, zhou, mean, nn); median is retrieve's default
retrieval_contrast: true      # reject segments closer to another gesture's examples (retrieve's default: on)
retrieval_warp_weight: 0      # DTAK weight of the warping steps: 0 (retrieve's default) .. 1 (Zhou's DTAK)
retrieval_velocity: false     # append the angles' velocities as features (the head recipes do)
retrieval_features: angles    # angles | kinematic: elbow/wrist positions and hand backs (hands), forward/up (head);
                              # kinematic helped the learned retriever on real arm gestures (docs/learned-retrieval.md)
retrieval_dim_weights: none   # none | consistency: weigh the DTAK kernel's dimensions by their
                              # consistency in the examples (retrieve --dim-weights; docs/retrieval.md)
retrieval_cohort: 0           # windows of the streams for cohort normalisation (retrieve --cohort;
                              # docs/retrieval.md); 0 = off, so the recorded RESULTS.md stay what they are
threshold: cv                 # cv (k-fold CV on the tune sessions) | examples | a number
threshold_folds: 3

# stage 6: the gesture-constrained DBN of the region
dbn_gestures: [so_what, to_fro, regress]  # detections it trains on (the sibling recipes' when run on this corpus)
dbn_states: 16                # in all, shared and exclusive
dbn_exclusive: 4              # states reserved for each gesture (0: all shared, the paper's), with
dbn_mean_prior: inf           # their motion means held at their k-means centres: the hands DBN that
dbn_deltas: false             # met the most constraint-fidelity goals (docs/dbn.md); true: motion
                              # with its velocities, synthesized by MLPG (smoother, fewer goals)
dbn_iterations: 100           # EM iterations at most
dbn_covariance: full
dbn_seed: 0
dbn_holdout: auto             # session left out of training, whose speech drives stage 7:
                              # auto = the last search session; a session name; none = train on all

# stage 7: synthesis from speech
synth_seconds: 20             # length of the synthesized clip (0 = the whole session)
synth_baseline: true          # also synthesize without a constraint ("none")

# stage 8: previews
render_size: 640x480
render_fps: 30                # or auto (the motion's)
render_examples: 3            # the best-scoring detections rendered
render_pad: 0.5               # seconds of context around each

# stage 9: discourse functions
analyze_tier: discourse       # the discourse-function tier (discourse.csv)
analyze_permutations: 1000    # permutations of the association tests
analyze_thumbnails: 1         # contact sheets of the best detections per gesture

# stage 10: the learned generator (torchgesture train-generator: a Lightning GRU), trained on
# stage 6's detections and sessions, synthesizing from stage 7's speech
gru_hidden: 64                # GRU hidden size
gru_layers: 1
gru_epochs: 30                # epochs at most (early stopping on a held-out share of the runs)
gru_patience: 5               # epochs without a better validation loss before stopping
gru_chunk_seconds: 4.0        # training chunk length
gru_seed: 0

# stage 11: learned retrieval (a frame encoder trained through soft DTAK, docs/learned-retrieval.md)
encoder_steps: 60             # training steps (60 beat 300 on the held-out streams there)
encoder_dim: 12               # embedding dimension
encoder_sigma: 0.5            # DTAK kernel width on the unit-sphere embeddings
encoder_gamma: 0.05           # soft-DTAK smoothing
encoder_temperature: 0.05     # InfoNCE temperature
encoder_seed: 0
encoder_count: 2              # encoders trained and averaged (learned_retriever's default)
encoder_raw_weight: 0.5       # the raw-angle DTAK's share of the learned retriever's score
encoder_contrast: false       # contrast in the learned retriever's decision (off: it lowered the F there)
