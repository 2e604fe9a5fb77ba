"""What a method is: the settings of prompt training and the registry of the methods the evaluation compares."""
