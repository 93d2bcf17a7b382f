<?xml version="1.0" encoding="utf-8"?>
<!-- Occlusion test: a closed 4 x 2.5 x 4 m room split into two bays by a 2 m high two-sided
     partition that runs from the back wall to 0.2 m short of the room's middle. The only light
     is a panel hanging in the right-hand bay, behind the partition, so the left bay (its floor,
     sphere and box, the partition's left face) is lit only indirectly, through the open front
     of the partition and the gap above it; light passing over the partition's top edge
     reaches only the upper left wall, and the partition's free end throws a sharp shadow
     edge across the left bay's floor. In the right bay a table on four legs and a capped
     cylindrical pedestal stand between the light and the floor and cast shadows.
     Exercises: visibility in the form factors, per-side patches of a twosided BSDF (one side
     bright, the other dim), tessellated cylinder and disk, thin boxes, shadows smaller than
     the default patch size. Integrator depth is unbounded (-1) so the path-traced reference
     is unbiased. -->
<scene version="3.0.0">
    <integrator type="path">
        <integer name="max_depth" value="-1"/>
    </integrator>

    <sensor type="perspective" id="camera">
        <float name="fov" value="74"/>
        <string name="fov_axis" value="smaller"/>
        <float name="near_clip" value="0.01"/>
        <float name="far_clip" value="100"/>
        <transform name="to_world">
            <lookat origin="-0.3, 1.7, 1.95" target="0.05, 0.8, -1.5" up="0, 1, 0"/>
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

    <bsdf type="diffuse" id="white">
        <rgb name="reflectance" value="0.78, 0.76, 0.72"/>
    </bsdf>
    <bsdf type="diffuse" id="grey">
        <rgb name="reflectance" value="0.45, 0.45, 0.45"/>
    </bsdf>
    <bsdf type="diffuse" id="wood">
        <rgb name="reflectance" value="0.55, 0.36, 0.2"/>
    </bsdf>
    <bsdf type="twosided" id="partition-bsdf">
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.7, 0.72, 0.78"/>
        </bsdf>
    </bsdf>

    <!-- Light in the right bay: a 0.7 x 0.7 m panel hanging 0.3 m below the ceiling, emitting
         downwards only (its unlit top shadows the ceiling above it). Hung rather than flush:
         flush, the ceiling patches straddling its rim (partly hidden behind it) would darken
         a ring around it under Gouraud shading. -->
    <shape type="rectangle" id="light">
        <transform name="to_world">
            <scale x="0.35" y="0.35"/>
            <rotate x="1" angle="90"/>
            <translate x="1.0" y="2.2" z="-1.0"/>
        </transform>
        <ref id="white"/>
        <emitter type="area">
            <rgb name="radiance" value="16, 14, 11"/>
        </emitter>
    </shape>

    <!-- Room: x in [-2, 2], y in [0, 2.5], z in [-2, 2]; every face points inwards. -->
    <!-- Floor and back wall are split where the partition meets them (x = 0), as a modeller
         would build them: patches must not straddle the partition, or Gouraud shading leaks
         the bright bay's radiosity into the dark one. -->
    <shape type="rectangle" id="floor-left">
        <transform name="to_world">
            <scale x="1" y="2"/>
            <rotate x="1" angle="-90"/>
            <translate x="-1"/>
        </transform>
        <ref id="grey"/>
    </shape>
    <shape type="rectangle" id="floor-right">
        <transform name="to_world">
            <scale x="1" y="2"/>
            <rotate x="1" angle="-90"/>
            <translate x="1"/>
        </transform>
        <ref id="grey"/>
    </shape>
    <shape type="rectangle" id="ceiling">
        <transform name="to_world">
            <scale x="2" y="2"/>
            <rotate x="1" angle="90"/>
            <translate y="2.5"/>
        </transform>
        <ref id="white"/>
    </shape>
    <shape type="rectangle" id="back-wall-left">
        <transform name="to_world">
            <scale x="1" y="1.25"/>
            <translate x="-1" y="1.25" z="-2"/>
        </transform>
        <ref id="white"/>
    </shape>
    <shape type="rectangle" id="back-wall-right">
        <transform name="to_world">
            <scale x="1" y="1.25"/>
            <translate x="1" y="1.25" z="-2"/>
        </transform>
        <ref id="white"/>
    </shape>
    <shape type="rectangle" id="front-wall">
        <transform name="to_world">
            <scale x="2" y="1.25"/>
            <rotate y="1" angle="180"/>
            <translate y="1.25" z="2"/>
        </transform>
        <ref id="white"/>
    </shape>
    <shape type="rectangle" id="left-wall">
        <transform name="to_world">
            <scale x="2" y="1.25"/>
            <rotate y="1" angle="90"/>
            <translate x="-2" y="1.25"/>
        </transform>
        <ref id="white"/>
    </shape>
    <shape type="rectangle" id="right-wall">
        <transform name="to_world">
            <scale x="2" y="1.25"/>
            <rotate y="1" angle="-90"/>
            <translate x="2" y="1.25"/>
        </transform>
        <ref id="white"/>
    </shape>

    <!-- Two-sided partition at x = 0, from the back wall to z = -0.2, 2 m high
         (a 0.5 m gap below the ceiling). Its front (+x) side faces the light. -->
    <shape type="rectangle" id="partition">
        <transform name="to_world">
            <scale x="0.9" y="1.0"/>
            <rotate y="1" angle="90"/>
            <translate x="0" y="1.0" z="-1.1"/>
        </transform>
        <ref id="partition-bsdf"/>
    </shape>

    <!-- Table under the light: 0.9 x 0.6 m top at 0.75 m on four legs. -->
    <shape type="cube" id="table-top">
        <transform name="to_world">
            <scale x="0.45" y="0.025" z="0.3"/>
            <translate x="1.15" y="0.75" z="-0.9"/>
        </transform>
        <ref id="wood"/>
    </shape>
    <shape type="cube" id="table-leg-1">
        <transform name="to_world">
            <scale x="0.03" y="0.3625" z="0.03"/>
            <translate x="0.75" y="0.3625" z="-1.15"/>
        </transform>
        <ref id="wood"/>
    </shape>
    <shape type="cube" id="table-leg-2">
        <transform name="to_world">
            <scale x="0.03" y="0.3625" z="0.03"/>
            <translate x="1.55" y="0.3625" z="-1.15"/>
        </transform>
        <ref id="wood"/>
    </shape>
    <shape type="cube" id="table-leg-3">
        <transform name="to_world">
            <scale x="0.03" y="0.3625" z="0.03"/>
            <translate x="0.75" y="0.3625" z="-0.65"/>
        </transform>
        <ref id="wood"/>
    </shape>
    <shape type="cube" id="table-leg-4">
        <transform name="to_world">
            <scale x="0.03" y="0.3625" z="0.03"/>
            <translate x="1.55" y="0.3625" z="-0.65"/>
        </transform>
        <ref id="wood"/>
    </shape>

    <!-- In front of the table: a pedestal (open cylinder r = 0.2 m, 0.75 m tall, capped by a
         disk) that shadows the floor towards the camera. -->
    <shape type="cylinder" id="pedestal">
        <transform name="to_world">
            <scale x="0.2" y="0.2" z="0.75"/>
            <rotate x="1" angle="-90"/>
            <translate x="1.1" z="0.3"/>
        </transform>
        <ref id="white"/>
    </shape>
    <shape type="disk" id="pedestal-top">
        <transform name="to_world">
            <scale value="0.2"/>
            <rotate x="1" angle="-90"/>
            <translate x="1.1" y="0.75" z="0.3"/>
        </transform>
        <ref id="white"/>
    </shape>

    <!-- In the indirectly lit left bay: a sphere on the floor and a box near the end of the
         partition. -->
    <shape type="sphere" id="sphere">
        <point name="center" x="-0.9" y="0.4" z="-0.9"/>
        <float name="radius" value="0.4"/>
        <ref id="white"/>
    </shape>
    <shape type="cube" id="box">
        <transform name="to_world">
            <scale value="0.25"/>
            <rotate y="1" angle="25"/>
            <translate x="-0.55" y="0.25" z="0.1"/>
        </transform>
        <ref id="white"/>
    </shape>
</scene>
