# expect: not_a_mapping.yaml: the top level must be a mapping
# why: a list at the top
- robot
- controller
