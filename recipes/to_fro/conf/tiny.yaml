# Smoke test (tests/test_recipes.py): a 3-minute corpus, a small DBN, tiny previews.
# Only the keys that differ from conf/default.yaml.
corpus_minutes: 3
corpus_session_minutes: 0.6    # 5 sessions: 2 examples, 2 tune, 1 search
corpus_examples_per_gesture: 4
dbn_states: 4
dbn_exclusive: 1              # of the 4 states, per gesture (the rest shared)
dbn_iterations: 3
synth_seconds: 3
synth_baseline: false
render_size: 96x72
render_fps: 10
render_examples: 1
render_pad: 0.2
analyze_permutations: 50
analyze_thumbnails: 0
gru_hidden: 8
gru_epochs: 2
gru_patience: 1
gru_chunk_seconds: 2.0
encoder_steps: 5
encoder_dim: 4
