scenario: segmentation_false_negative
doc: "the segmenter misses every part in the first image of the origin bin"
faults:
  - type: segmentation_false_negative
    when: {on_start: localize}
