# Recipe shake: the head shake (head) on the synthetic corpus.
# Each key's prefix names the stage that first reads it (corpus 0, reduce 1, segment and
# prefilter 2, retrieval and threshold 3, evaluate 5, dbn 6, synth 7, render 8, analyze 9):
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
retrieval_contrast: false     # reject segments closer to another gesture's examples (retrieve's default: off)
threshold: cv                 # cv (k-fold CV on the tune sessions) | examples | a number
threshold_folds: 3

# stage 6: the gesture-constrained DBN of the region
dbn_gestures: [shake, nod]    # detections it trains on (the sibling recipes' when run on this corpus)
dbn_states: 16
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
