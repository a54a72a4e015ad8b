# A SuperGlue-style pairs file (name0 name1 rot0 rot1 K0[9] K1[9] T_0to1[16]) and its image folder
kind: pairs
name: pairs
pairs_file: null
image_dir: null           # default: the pairs file's folder
