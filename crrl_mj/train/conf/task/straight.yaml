# scenario: straight
name: straight
