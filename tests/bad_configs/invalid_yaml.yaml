# expect: invalid_yaml.yaml: not valid YAML at line
# why: unbalanced brackets
name: bad
robot: {name: planar4
controller: {}
