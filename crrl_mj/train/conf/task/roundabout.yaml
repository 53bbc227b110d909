# scenario: roundabout
name: roundabout
