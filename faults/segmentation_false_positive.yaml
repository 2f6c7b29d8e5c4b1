scenario: segmentation_false_positive
doc: "a phantom part on bare floor, top score, in the first image"
faults:
  - type: segmentation_false_positive
    when: {on_start: localize}
