# Eight runs of the bench sequence synth-30 (seeds 0..7): the local-pool vs one-after-another
# and local-pool vs Ray measurements of `vio batch`.
sequences: [bench:synth-30]
seeds: [0, 1, 2, 3, 4, 5, 6, 7]
