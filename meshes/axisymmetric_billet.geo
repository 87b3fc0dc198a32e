// Axisymmetric billet of Liu, Dong & Li (2009): r in [0, 20] mm, z in [0, 18] mm,
// 21 x 19 nodes (399 nodes / 360 quads). Same as dolfinx_efg.billets.axisymmetric_billet().
// Tags: 1 bottom (z = 0), 2 outer radius (r = 20), 3 top, 4 axis (r = 0); surface 1.
R = 20; H = 18; NR = 20; NZ = 18;
Point(1) = {0, 0, 0}; Point(2) = {R, 0, 0}; Point(3) = {R, H, 0}; Point(4) = {0, H, 0};
Line(1) = {1, 2}; Line(2) = {2, 3}; Line(3) = {3, 4}; Line(4) = {4, 1};
Curve Loop(1) = {1, 2, 3, 4};
Plane Surface(1) = {1};
Transfinite Curve {1, 3} = NR + 1;
Transfinite Curve {2, 4} = NZ + 1;
Transfinite Surface {1} = {1, 2, 3, 4};
Recombine Surface {1};
Physical Curve(1) = {1}; Physical Curve(2) = {2}; Physical Curve(3) = {3}; Physical Curve(4) = {4};
Physical Surface(1) = {1};
