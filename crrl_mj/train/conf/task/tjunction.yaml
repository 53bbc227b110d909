# scenario: tjunction
name: tjunction
