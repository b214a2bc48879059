# Smoke test (tests/test_recipes.py): two targets, three examples each, two short streams.
gesture: [wave_both, guide]
corpus_targets: [wave-both-hands, guide]
corpus_distractors: [walk, bow]
corpus_examples_per_target: 3
corpus_max_takes_per_target: 3
corpus_max_distractor_takes: 6
corpus_tune_streams: 1
corpus_search_streams: 1
render_size: 96x72
render_fps: 10
render_examples: 1
render_pad: 0.2
encoder_steps: 5
encoder_dim: 4
