<?xml version="1.0" encoding="utf-8"?>
<!-- Curved emitters: a closed 4 x 2.6 x 4 m room lit only by area lights on shapes that
     diffrad tessellates itself: a warm paper-globe lantern (sphere emitter, r = 0.3 m) hanging
     over a low wooden table, and a cool light column (open cylinder emitter, r = 0.12 m,
     0.75 m tall) standing on the floor, capped by a disk emitter; a white ball lies between
     them. The emitters are large and dim rather than small and bright, so the path-traced
     reference stays low-noise and the silhouettes of the tessellated shapes (inscribed
     polyhedra) against the analytic ones cost little relative MSE.
     Exercises: emission evaluated on tessellated spheres, cylinders and disks. Their patch
     areas, hence their emitted power, are those of the inscribed polyhedra: at the default
     patch size the lantern's icosphere (level 2) has 1.9% less area than the sphere Mitsuba
     renders, the 32-sided disk 0.6% and the cylinder 0.2%. Also mixed warm/cool light and
     soft contact shadows. Integrator depth is unbounded (-1) so the path-traced reference
     is unbiased. -->
<scene version="3.0.0">
    <integrator type="path">
        <integer name="max_depth" value="-1"/>
    </integrator>

    <sensor type="perspective" id="camera">
        <float name="fov" value="72"/>
        <string name="fov_axis" value="smaller"/>
        <float name="near_clip" value="0.01"/>
        <float name="far_clip" value="100"/>
        <transform name="to_world">
            <lookat origin="0, 1.45, 1.9" target="0, 0.95, -2" up="0, 1, 0"/>
        </transform>
        <sampler type="independent">
            <integer name="sample_count" value="64"/>
        </sampler>
        <film type="hdrfilm">
            <integer name="width" value="256"/>
            <integer name="height" value="256"/>
            <string name="pixel_format" value="rgb"/>
            <string name="component_format" value="float32"/>
            <rfilter type="gaussian"/>
        </film>
    </sensor>

    <bsdf type="diffuse" id="wall">
        <rgb name="reflectance" value="0.75, 0.72, 0.66"/>
    </bsdf>
    <bsdf type="diffuse" id="wood">
        <rgb name="reflectance" value="0.45, 0.3, 0.18"/>
    </bsdf>
    <bsdf type="diffuse" id="white">
        <rgb name="reflectance" value="0.8, 0.8, 0.8"/>
    </bsdf>
    <bsdf type="diffuse" id="paper">
        <rgb name="reflectance" value="0.85, 0.8, 0.7"/>
    </bsdf>

    <!-- Room: x in [-2, 2], y in [0, 2.6], z in [-2, 2]; every face points inwards. -->
    <shape type="rectangle" id="floor">
        <transform name="to_world">
            <scale x="2" y="2"/>
            <rotate x="1" angle="-90"/>
        </transform>
        <ref id="wood"/>
    </shape>
    <shape type="rectangle" id="ceiling">
        <transform name="to_world">
            <scale x="2" y="2"/>
            <rotate x="1" angle="90"/>
            <translate y="2.6"/>
        </transform>
        <ref id="white"/>
    </shape>
    <shape type="rectangle" id="back-wall">
        <transform name="to_world">
            <scale x="2" y="1.3"/>
            <translate y="1.3" z="-2"/>
        </transform>
        <ref id="wall"/>
    </shape>
    <shape type="rectangle" id="front-wall">
        <transform name="to_world">
            <scale x="2" y="1.3"/>
            <rotate y="1" angle="180"/>
            <translate y="1.3" z="2"/>
        </transform>
        <ref id="wall"/>
    </shape>
    <shape type="rectangle" id="left-wall">
        <transform name="to_world">
            <scale x="2" y="1.3"/>
            <rotate y="1" angle="90"/>
            <translate x="-2" y="1.3"/>
        </transform>
        <ref id="wall"/>
    </shape>
    <shape type="rectangle" id="right-wall">
        <transform name="to_world">
            <scale x="2" y="1.3"/>
            <rotate y="1" angle="-90"/>
            <translate x="2" y="1.3"/>
        </transform>
        <ref id="wall"/>
    </shape>

    <!-- Lantern: a warm glowing sphere hanging over a low wooden table. -->
    <shape type="sphere" id="lantern">
        <point name="center" x="-0.8" y="1.75" z="-0.8"/>
        <float name="radius" value="0.3"/>
        <ref id="paper"/>
        <emitter type="area">
            <rgb name="radiance" value="4.5, 3.4, 2.0"/>
        </emitter>
    </shape>
    <shape type="cube" id="table">
        <transform name="to_world">
            <scale x="0.45" y="0.25" z="0.35"/>
            <translate x="-0.8" y="0.25" z="-0.8"/>
        </transform>
        <ref id="wood"/>
    </shape>

    <!-- Light column: a cool glowing open cylinder standing on the floor, with a glowing
         disk on top. -->
    <shape type="cylinder" id="column">
        <transform name="to_world">
            <scale x="0.12" y="0.12" z="0.75"/>
            <rotate x="1" angle="-90"/>
            <translate x="0.9" z="-1.2"/>
        </transform>
        <ref id="white"/>
        <emitter type="area">
            <rgb name="radiance" value="2.2, 2.8, 3.6"/>
        </emitter>
    </shape>
    <shape type="disk" id="column-top">
        <transform name="to_world">
            <scale value="0.12"/>
            <rotate x="1" angle="-90"/>
            <translate x="0.9" y="0.75" z="-1.2"/>
        </transform>
        <ref id="white"/>
        <emitter type="area">
            <rgb name="radiance" value="2.2, 2.8, 3.6"/>
        </emitter>
    </shape>

    <!-- A white ball on the floor between the lights. -->
    <shape type="sphere" id="ball">
        <point name="center" x="0.15" y="0.25" z="-0.6"/>
        <float name="radius" value="0.25"/>
        <ref id="white"/>
    </shape>
</scene>
