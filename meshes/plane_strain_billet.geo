// Plane-strain billet of Liu, Dong & Li (2009): 40 x 40 mm, 21 x 21 nodes (441 nodes / 400 quads).
// Same geometry and tags as dolfinx_efg.billets.plane_strain_billet(); change N for other resolutions.
// Tags: 1 bottom (y = 0), 2 right, 3 top, 4 left; surface 1.
W = 40; H = 40; N = 20;
Point(1) = {0, 0, 0}; Point(2) = {W, 0, 0}; Point(3) = {W, H, 0}; Point(4) = {0, H, 0};
Line(1) = {1, 2}; Line(2) = {2, 3}; Line(3) = {3, 4}; Line(4) = {4, 1};
Curve Loop(1) = {1, 2, 3, 4};
Plane Surface(1) = {1};
Transfinite Curve {1, 2, 3, 4} = N + 1;
Transfinite Surface {1} = {1, 2, 3, 4};
Recombine Surface {1};
Physical Curve(1) = {1}; Physical Curve(2) = {2}; Physical Curve(3) = {3}; Physical Curve(4) = {4};
Physical Surface(1) = {1};
