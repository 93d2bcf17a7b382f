<?xml version="1.0" encoding="utf-8"?>
<!-- Inverse lighting test (issue 15): a closed 4 x 3 x 5 m room whose whole ceiling is one
     area emitter, a grid of 4 x 4 panels (1 x 1.25 m) of which 7 are lit at different
     strengths (textures/ceiling_panels.exr: radiance 0 to 8 W/m^2/sr, nearest filtering).
     Neither camera sees the ceiling (both look across the room, at the walls up to just
     below it): the panels' strengths are in the images only through the light they throw
     on the walls, the floor and the two boxes. A user who does not know
     which panels are on fits the ceiling's emission map (`diffrad fit` with
     `emission-map:ceiling`). The ceiling also reflects (0.7). Integrator depth -1: the
     path-traced targets are unbiased. -->
<scene version="3.0.0">
    <integrator type="path">
        <integer name="max_depth" value="-1"/>
    </integrator>

    <sensor type="perspective" id="front">
        <float name="fov" value="36"/>
        <string name="fov_axis" value="y"/>
        <transform name="to_world">
            <lookat origin="0, 1.5, 2.4" target="0, 1.2, -2.5" up="0, 1, 0"/>
        </transform>
        <sampler type="independent">
            <integer name="sample_count" value="16"/>
        </sampler>
        <film type="hdrfilm">
            <integer name="width" value="160"/>
            <integer name="height" value="120"/>
            <string name="pixel_format" value="rgb"/>
            <rfilter type="gaussian"/>
        </film>
    </sensor>

    <sensor type="perspective" id="corner">
        <float name="fov" value="34"/>
        <string name="fov_axis" value="y"/>
        <transform name="to_world">
            <lookat origin="1.7, 1.4, -2.3" target="-1.6, 1.1, 2.5" up="0, 1, 0"/>
        </transform>
        <sampler type="independent">
            <integer name="sample_count" value="16"/>
        </sampler>
        <film type="hdrfilm">
            <integer name="width" value="160"/>
            <integer name="height" value="120"/>
            <string name="pixel_format" value="rgb"/>
            <rfilter type="gaussian"/>
        </film>
    </sensor>

    <bsdf type="diffuse" id="white">
        <rgb name="reflectance" value="0.7, 0.7, 0.7"/>
    </bsdf>

    <shape type="rectangle" id="ceiling">
        <transform name="to_world">
            <scale x="2" y="2.5"/>
            <rotate x="1" angle="90"/>
            <translate y="3"/>
        </transform>
        <ref id="white"/>
        <emitter type="area">
            <texture type="bitmap" name="radiance">
                <string name="filename" value="textures/ceiling_panels.exr"/>
                <string name="filter_type" value="nearest"/>
            </texture>
        </emitter>
    </shape>
    <shape type="rectangle" id="floor">
        <transform name="to_world">
            <scale x="2" y="2.5"/>
            <rotate x="1" angle="-90"/>
        </transform>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.55, 0.5, 0.45"/>
        </bsdf>
    </shape>
    <shape type="rectangle" id="back">
        <transform name="to_world">
            <scale x="2" y="1.5"/>
            <translate y="1.5" z="-2.5"/>
        </transform>
        <ref id="white"/>
    </shape>
    <shape type="rectangle" id="front-wall">
        <transform name="to_world">
            <scale x="2" y="1.5"/>
            <rotate y="1" angle="180"/>
            <translate y="1.5" z="2.5"/>
        </transform>
        <ref id="white"/>
    </shape>
    <shape type="rectangle" id="left">
        <transform name="to_world">
            <scale x="2.5" y="1.5"/>
            <rotate y="1" angle="90"/>
            <translate x="-2" y="1.5"/>
        </transform>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.6, 0.25, 0.2"/>
        </bsdf>
    </shape>
    <shape type="rectangle" id="right">
        <transform name="to_world">
            <scale x="2.5" y="1.5"/>
            <rotate y="1" angle="-90"/>
            <translate x="2" y="1.5"/>
        </transform>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.25, 0.5, 0.3"/>
        </bsdf>
    </shape>
    <shape type="cube" id="tall-box">
        <transform name="to_world">
            <scale x="0.35" y="0.8" z="0.35"/>
            <rotate y="1" angle="20"/>
            <translate x="-0.7" y="0.8" z="-0.9"/>
        </transform>
        <ref id="white"/>
    </shape>
    <shape type="cube" id="low-box">
        <transform name="to_world">
            <scale x="0.5" y="0.3" z="0.5"/>
            <rotate y="1" angle="-15"/>
            <translate x="0.9" y="0.3" z="0.2"/>
        </transform>
        <ref id="white"/>
    </shape>
</scene>
