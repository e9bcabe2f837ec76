tool
extends EditorPlugin
# The addon's scripts are used by path (preload("res://addons/iik/...")); enabling the plugin
# only makes the project list it. Nothing is registered in the editor.
